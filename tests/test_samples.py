"""Wire precision of companion samples and the correction quaternion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.samples import ImuSample, correction_roundtrip, pitch_to_quaternion, quantize_sample, quaternion_to_euler
from sitl_shim import kernel as K
from sitl_shim.vehicle import Vehicle


def test_vehicle_sample_carries_reference_and_applied_control():
    veh = Vehicle(seed=0, reference=[(0.0, 0.1)])
    rows = []
    for _ in range(5):
        veh.sense()
        s = veh.sample()
        rows.append(veh.actuate().copy())
        assert s.reference_pitch_rad == 0.1
    # the applied control at step k is the one the firmware produced at step k-1
    veh.sense()
    assert veh.sample().u_pitch_nm == rows[-1][K.T_U_PITCH]


def test_quantize_is_float32_and_idempotent():
    s = ImuSample(0.0123456789, 0.1234567891, 0.01, -0.02, 0.1, 0.2, 0.3, 0.0, 0.0, -9.81, math.radians(10), 0.0123)
    q = quantize_sample(s)
    assert q.pitch_rad == float(np.float32(s.pitch_rad))
    assert q.time_s == pytest.approx(0.012346, abs=1e-12)
    assert quantize_sample(q) == q
    assert q.is_finite()


@pytest.mark.parametrize("pitch_deg", [-45.0, -8.0, 0.0, 2.0, 10.0, 30.0])
def test_quaternion_roundtrip_is_close(pitch_deg):
    p = math.radians(pitch_deg)
    assert correction_roundtrip(p) == pytest.approx(p, abs=1e-6)
    r, pitch, y = quaternion_to_euler(pitch_to_quaternion(p, 0.1, -0.3))
    assert (r, pitch, y) == pytest.approx((0.1, p, -0.3), abs=1e-6)


def test_bad_quaternion_raises():
    with pytest.raises(ValueError):
        quaternion_to_euler((0.0, 0.0, 0.0, 0.0))
