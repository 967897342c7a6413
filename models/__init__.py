"""The shipped forests (ONNX and their manifests): package data, read by :mod:`aftc_companion.io.models`."""
