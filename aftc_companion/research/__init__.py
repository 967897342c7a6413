"""The paper's reproduction and our studies: the closed loop in process, training, evaluation
suites, benchmarks and the sklearn-to-ONNX forest compiler.

Research imports the core, io and the simulator (``sitl_shim``); nothing but the command line
imports research (``docs/architecture.md``).
"""
