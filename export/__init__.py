"""Offline, per object: synthetic data, training, ONNX export, INT8, bundle."""
