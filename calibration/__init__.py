"""Calibration of UWB node offsets C_i^k and range biases."""
