"""The numerical core: samples, LADRC primitives, tracker, witness, features, forest runtime,
decision and diagnosis.

It imports numpy, pywt, numba, pydantic and onnx (to read a model's graph), and nothing
of ours outside ``aftc_companion.core``: no MAVLink, socket, asyncio, clock or file. Time is an
argument, randomness an injected generator. ``docs/architecture.md`` draws the layers.
"""
