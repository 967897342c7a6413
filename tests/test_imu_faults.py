"""Faults on every sensor and axis: the fault syntax, the kernel's IMU faults, and how each acts.

The syntax ``[SENSOR=]KIND:SIZE@T`` with its units and refusals; each kind on the raw IMU
against a healthy twin of the same seed (at the onset step the plant is still the twin's, so
the difference is the fault's own arithmetic); and in flight, as on a PX4 (issue 21): a gyro
bias turns the vehicle at minus the bias while the estimate, propagated with the same gyro,
stays level until the accelerometer correction and the bias estimate pull it back; a stuck
gyro opens the rate loop; an accelerometer bias tilts the estimate by atan(b / g).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import SENSORS, FaultSpec, parse_fault
from sitl_shim import kernel as K
from sitl_shim.params import SimulationParams
from sitl_shim.scenario import ReferenceStep, ScenarioConfig, run_batch
from sitl_shim.vehicle import Vehicle
from tests.conftest import DEG, DT_S

PX4 = SimulationParams(profile="px4")
LEVEL = (ReferenceStep(t_s=0.0, pitch_rad=0.0),)


# --- the syntax ------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "text, sensor, imu, kind, value, unit",
    [
        ("hard_over:2@1.5", "pitch", None, FaultKind.HARD_OVER, 2 * DEG, "deg"),
        ("pitch=hard_over:2@1.5", "pitch", None, FaultKind.HARD_OVER, 2 * DEG, "deg"),
        ("roll=stuck:hold@2", "roll", None, FaultKind.STUCK, None, "deg"),
        ("yaw=outlier:10@2", "yaw", None, FaultKind.OUTLIER, 10 * DEG, "deg"),
        ("gyro_y=hard_over:20@3", "gyro_y", 0, FaultKind.HARD_OVER, 20 * DEG, "deg/s"),
        ("imu0.gyro_x=slow_varying:1.2@3", "gyro_x", 0, FaultKind.SLOW_VARYING, 1.2, "gain"),
        ("imu2.accel_z=noise:5@4", "accel_z", 2, FaultKind.NOISE, 5.0, "gain"),
        ("imu1.gyro_z=drift:0.5@4", "gyro_z", 1, FaultKind.DRIFT, 0.5 * DEG, "deg/s/s"),
        ("accel_x=hard_over:1.5@1", "accel_x", 0, FaultKind.HARD_OVER, 1.5, "m/s^2"),
        ("accel_y=drift:0.1@1", "accel_y", 0, FaultKind.DRIFT, 0.1, "m/s^2/s"),
        (" GYRO_Y = Hard_Over : 3 @ 2 ", "gyro_y", 0, FaultKind.HARD_OVER, 3 * DEG, "deg/s"),
    ],
)
def test_the_fault_syntax_names_a_sensor_a_kind_and_a_size_in_the_sensors_unit(text, sensor, imu, kind, value, unit):
    f = parse_fault(text)
    assert (f.sensor, f.imu, f.kind, f.unit) == (sensor, imu, kind, unit)
    assert f.value == (None if value is None else pytest.approx(value, rel=1e-12))
    assert parse_fault(f.text()) == f  # the canonical text reads back
    doc = f.to_json()
    assert doc["sensor"] == sensor and doc["imu"] == imu and doc["kind"] == kind.label


def test_pitch_faults_read_as_before():
    f = parse_fault("hard_over:2@1.5")
    assert f == FaultSpec(kind=FaultKind.HARD_OVER, t_s=1.5, value=2 * DEG)  # the default sensor is pitch
    assert f.text() == "hard_over:2@1.5" and f.to_json() == {"kind": "hard_over", "size": pytest.approx(2.0), "t_s": 1.5, "sensor": "pitch", "imu": None}


@pytest.mark.parametrize(
    "text, why",
    [
        ("pitch=noise:2@1", "IMU channel"),
        ("roll=drift:1@1", "IMU channel"),
        ("imu1.pitch=hard_over:1@1", "attitude output"),
        ("imu3.gyro_x=hard_over:1@1", "0 to 2"),
        ("magnetometer=hard_over:1@1", "unknown sensor"),
        ("gyro_x=hard_over:2500@1", "2000 deg/s"),
        ("accel_z=hard_over:200@1", r"156.906 m/s\^2"),
        ("gyro_y=noise:-1@1", "noise gain"),
        ("gyro_y=unknown:1@1", "not a fault kind"),
        ("gyro_y=hard_over:1", "KIND:SIZE@T"),
    ],
)
def test_a_fault_no_sensor_can_have_is_refused_with_the_reason(text, why):
    with pytest.raises(ValueError, match=why):
        parse_fault(text)


def test_every_sensor_name_has_its_kernel_code():
    assert SENSORS.index("pitch") == K.SENSOR_PITCH and SENSORS.index("roll") == K.SENSOR_ROLL and SENSORS.index("yaw") == K.SENSOR_YAW
    assert SENSORS.index("gyro_x") == K.SENSOR_GYRO and SENSORS.index("accel_x") == K.SENSOR_ACCEL
    assert (int(FaultKind.NOISE), int(FaultKind.DRIFT)) == (K.KIND_NOISE, K.KIND_DRIFT)


def test_a_vehicle_refuses_a_fault_of_an_imu_it_does_not_have():
    veh = Vehicle(PX4, seed=0)  # two IMUs, the px4 profile's default
    with pytest.raises(ValueError, match="IMU 2 needs a vehicle with 3 IMUs; this one has 2"):
        veh.inject_fault(parse_fault("imu2.gyro_y=hard_over:5@1"))
    veh.inject_fault(parse_fault("imu1.gyro_y=hard_over:5@1"))
    one = Vehicle(SimulationParams(profile="px4", imus=1), seed=0)
    with pytest.raises(ValueError, match="IMU 1 needs a vehicle with 2 IMUs; this one has 1"):
        one.inject_fault(parse_fault("imu1.gyro_y=hard_over:5@1"))
    assert one.faults == ()  # nothing held
    with pytest.raises(ValueError, match="one IMU"):
        SimulationParams(imus=2)  # the paper profile


# --- each kind on the raw IMU, against a healthy twin ---------------------------------------------

ONSET_S = 0.5
ONSET_K = round(ONSET_S / DT_S)


def _raw(fault: str | None, column: int, steps: int = ONSET_K + 3, sim=PX4) -> np.ndarray:
    veh = Vehicle(sim, seed=4, reference=[(0.0, 0.0)], faults=[parse_fault(fault)] if fault else [])
    out = []
    for _ in range(steps):
        out.append(veh.sense()[column])
        veh.actuate()
    return np.array(out)


@pytest.mark.parametrize("channel, column, unit", [("gyro_x", K.T_GYRO_RAW, DEG), ("gyro_y", K.T_GYRO_RAW + 1, DEG), ("gyro_z", K.T_GYRO_RAW + 2, DEG), ("accel_x", K.T_ACC_RAW, 1.0), ("accel_y", K.T_ACC_RAW + 1, 1.0), ("accel_z", K.T_ACC_RAW + 2, 1.0)])
def test_each_kind_acts_on_the_raw_imu_channel_it_names(channel, column, unit):
    healthy = _raw(None, column)
    k = ONSET_K
    hard = _raw(f"{channel}=hard_over:3@{ONSET_S}", column)
    np.testing.assert_array_equal(hard[:k], healthy[:k])
    assert hard[k] - healthy[k] == pytest.approx(3 * unit, rel=1e-9)
    gain = _raw(f"{channel}=slow_varying:1.5@{ONSET_S}", column)
    assert gain[k] == pytest.approx(1.5 * healthy[k], rel=1e-12)
    stuck = _raw(f"{channel}=stuck:hold@{ONSET_S}", column, steps=k + 50)
    assert np.all(stuck[k:] == healthy[k]) and len(set(healthy[k : k + 50])) > 1
    spike = _raw(f"{channel}=outlier:10@{ONSET_S}", column)
    assert spike[k] - healthy[k] == pytest.approx(10 * unit, rel=1e-9)
    drift = _raw(f"{channel}=drift:2@{ONSET_S}", column)
    assert drift[k] == healthy[k] and drift[k + 1] - healthy[k + 1] == pytest.approx(2 * unit * DT_S, rel=1e-6)
    # a noise gain multiplies the white noise: the extra is (gain - 1) times the same draw
    d3 = _raw(f"{channel}=noise:3@{ONSET_S}", column)[k] - healthy[k]
    d5 = _raw(f"{channel}=noise:5@{ONSET_S}", column)[k] - healthy[k]
    assert d3 != 0.0 and d5 / d3 == pytest.approx(2.0, rel=1e-9)
    assert _raw(f"{channel}=noise:1@{ONSET_S}", column)[k] == healthy[k]


def test_other_channels_and_the_paper_profile_see_imu_faults_as_theirs():
    k = ONSET_K
    assert np.array_equal(_raw(f"gyro_y=hard_over:3@{ONSET_S}", K.T_GYRO_RAW)[: k + 1], _raw(None, K.T_GYRO_RAW)[: k + 1])  # x untouched at onset
    paper = SimulationParams()
    d = _raw(f"gyro_y=hard_over:3@{ONSET_S}", K.T_GYRO_Y, sim=paper) - _raw(None, K.T_GYRO_Y, sim=paper)
    assert d[k - 1] == 0.0 and d[k] == pytest.approx(3 * DEG, rel=1e-9)
    d = _raw(f"roll=hard_over:2@{ONSET_S}", K.T_ROLL_MEAS, sim=paper) - _raw(None, K.T_ROLL_MEAS, sim=paper)
    assert d[k - 1] == 0.0 and d[k] == pytest.approx(2 * DEG, rel=1e-9)


# --- in flight, as on a PX4 ----------------------------------------------------------------------------

T_F = 2.0


def _fly(fault: str, duration_s: float = 12.0, seeds=range(3)):
    return run_batch([ScenarioConfig(seed=s, duration_s=duration_s, reference=LEVEL, faults=(parse_fault(fault),), sim=PX4) for s in seeds])


def _at(trace, name, t_s):
    return float(trace[name][np.searchsorted(trace["time_s"], t_s)])


def test_a_gyro_bias_turns_the_vehicle_while_its_estimate_stays_level_until_the_estimator_pulls_it_back():
    bias = 2.0  # deg/s on y
    for r in _fly(f"gyro_y=hard_over:{bias}@{T_F}"):
        tr = r.trace
        moved = math.degrees(_at(tr, "pitch_true_rad", T_F + 0.5) - _at(tr, "pitch_true_rad", T_F))
        assert moved == pytest.approx(-bias * 0.5, rel=0.25)  # rotating at minus the bias
        window = (tr["time_s"] >= T_F) & (tr["time_s"] < T_F + 0.5)
        assert np.abs(np.degrees(tr["pitch_est_rad"][window])).max() < 0.15  # the estimate, on the same gyro, sees nothing
        # the accelerometer's tilt correction holds the error (w_acc tilt = bias: about 10 deg at most) ...
        late = tr["time_s"] >= T_F + 4.0
        assert -10.0 < np.degrees(tr["pitch_true_rad"][late]).min() < -4.0
        # ... and the bias estimate learns the bias, which brings the vehicle back
        assert math.degrees(_at(tr, "gyro_bias_est_y_rad_s", 11.9)) > 0.35 * bias
        assert abs(math.degrees(_at(tr, "pitch_true_rad", 11.9))) < abs(np.degrees(tr["pitch_true_rad"][late]).min())
        assert np.abs(np.degrees(tr["roll_true_rad"])).max() < 0.3  # on its own axis


def test_a_stuck_gyro_opens_the_rate_loop():
    for r in _fly(f"gyro_y=stuck:hold@{T_F}", duration_s=T_F + 1.5):
        tr = r.trace
        before = tr["time_s"] < T_F
        assert np.abs(np.degrees(tr["pitch_true_rad"][before])).max() < 0.3
        assert np.abs(np.degrees(tr["pitch_true_rad"])).max() > 5.0  # departs within a second and a half


def test_an_accelerometer_bias_tilts_the_estimate_and_the_vehicle_by_atan_b_over_g():
    b = 0.5
    for r in _fly(f"accel_x=hard_over:{b}@{T_F}", duration_s=40.0, seeds=[0]):
        tr = r.trace
        tilt = math.degrees(math.atan2(b, 9.81))
        assert math.degrees(_at(tr, "pitch_true_rad", 39.9)) == pytest.approx(-tilt, rel=0.1)
        assert abs(math.degrees(_at(tr, "pitch_est_rad", 39.9))) < 0.2  # the estimate believes it level


@pytest.mark.parametrize("sensor, trace_name, size", [("roll", "roll_true_rad", 2.0), ("yaw", "yaw_true_rad", 5.0)])
def test_attitude_output_faults_on_roll_and_yaw_act_as_pitch_faults_do(sensor, trace_name, size):
    for r in _fly(f"{sensor}=hard_over:{size}@{T_F}", duration_s=10.0, seeds=[1]):
        tr = r.trace
        assert abs(math.degrees(_at(tr, trace_name, T_F - 0.01))) < 0.3
        # the firmware flies the faulty angle to the setpoint: the vehicle sits at minus the bias
        assert math.degrees(_at(tr, trace_name, 9.9)) == pytest.approx(-size, abs=0.25 * size)


def test_the_replays_estimator_has_the_px4_profiles_weights():
    """One estimator, two callers: the simulated vehicle's weights (Px4SensingParams) are the replay's (EstimatorGains)."""
    from aftc_companion.core.estimator import EstimatorGains
    from sitl_shim.params import Px4SensingParams

    p, g = Px4SensingParams(), EstimatorGains()
    assert (p.accel_weight, p.heading_weight, p.gyro_bias_weight, p.gyro_bias_max_rad_s, p.bias_spin_rate_max_rad_s) == (
        g.accel_weight, g.heading_weight, g.gyro_bias_weight, g.gyro_bias_max_rad_s, g.bias_spin_rate_max_rad_s,
    )
