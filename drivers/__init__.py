"""kinlearn.drivers"""
