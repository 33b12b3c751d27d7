"""kinlearn.robots"""
