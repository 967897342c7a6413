"""Shared fixtures and constants of the test suite."""

from __future__ import annotations

import math

import pytest

from sitl_shim.params import ImuParams, SimulationParams

DT_S = 1e-3  # 1 kHz IMU and firmware
DEG = math.pi / 180.0

#: every IMU noise figure zero: the deterministic response
NOISE_FREE_IMU = ImuParams(**{name: 0.0 for name in ImuParams.model_fields})


@pytest.fixture
def noise_free_sim() -> SimulationParams:
    """Paper's 10 % model uncertainty, no sensor noise."""
    return SimulationParams(imu=NOISE_FREE_IMU)


@pytest.fixture(scope="session")
def witness_models():
    """Our method's shipped forests, loaded once per session (a few seconds)."""
    from aftc_companion.io.models import load_models

    return load_models("ours")


@pytest.fixture(scope="session")
def golden_models():
    """Both model sets, by model-set name, for the golden closed-loop cases."""
    from .closed_loop_golden import load_golden_models

    return load_golden_models()
