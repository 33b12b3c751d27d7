"""kinlearn.calibration"""
