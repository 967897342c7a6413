"""MAVLink mapping of samples and corrections: exact at wire precision."""

from __future__ import annotations

import dataclasses

import math
import random

import numpy as np
import pytest

from aftc_companion.io import mavlink_codec as codec
from aftc_companion.io.mavlink_codec import mavlink
from aftc_companion.core.samples import PITCH_MOMENT_SCALE_NM, ImuSample, correction_roundtrip, quantize_sample
from sitl_shim import kernel as K
from aftc_companion.core.faults import parse_fault
from sitl_shim.vehicle import Vehicle

SEED = 11
STEPS = 1500  # 1.5 s at 1 kHz, through two faults


def _wire(msgs, system_id=1, component_id=1):
    """Pack and parse back, as a receiver sees the messages."""
    tx = mavlink.MAVLink(None, system_id, component_id)
    rx = mavlink.MAVLink(None, 0, 0)
    out = []
    for m in msgs:
        out.extend(rx.parse_buffer(m.pack(tx)) or [])
        tx.seq = (tx.seq + 1) % 256
    return out


def _vehicle_steps(n=STEPS):
    """(sample, altitude) of a noisy vehicle with a hard-over and an outlier."""
    veh = Vehicle(seed=SEED, reference=[(0.0, math.radians(10))], faults=[parse_fault("hard_over:2@0.5"), parse_fault("outlier:40@1.0")])
    for _ in range(n):
        row = veh.sense()
        yield veh.sample(), float(row[K.T_ALT_MEAS])
        veh.actuate()


def test_assembled_sample_equals_quantized_vehicle_sample():
    asm = codec.SampleAssembler(system_id=1, component_id=1)
    count = 0
    for sample, alt in _vehicle_steps():
        got = [asm.add(m) for m in _wire(codec.sample_messages(sample, alt))]
        assert got[:3] == [None, None, None]  # ATTITUDE, last, makes the sample
        assert got[3] == quantize_sample(sample)
        count += 1
    assert (asm.samples, asm.late) == (count, 0)
    assert asm.unjoined == {"HIGHRES_IMU": 0, "ATTITUDE_TARGET": 0, "ACTUATOR_CONTROL_TARGET": 0}


def _px4_like(sample: ImuSample, imu_lag_us: int = 0, act_lag_us: int = 300):
    """Messages as PX4 stamps them: the actuator topic after the gyro, the attitude in ms."""
    t_us = round(sample.time_s * 1e6)
    imu = codec.highres_imu_message(sample)
    imu.time_usec = t_us - imu_lag_us
    act = codec.actuator_control_target_message(sample)
    act.time_usec = t_us + act_lag_us
    return [imu, act, codec.attitude_message(sample)]


def test_unaligned_streams_at_other_rates_are_joined_with_their_latest_values():
    """PX4-like: attitude at 250 Hz, IMU at 250 Hz, setpoint at 50 Hz, the actuator topic 300 us
    after the gyro; each attitude makes a sample with the newest value of each stream."""
    asm = codec.SampleAssembler()
    out = []
    for k in range(100):
        t = 10.0 + 0.004 * k
        s = ImuSample(t, 0.01 * k, 0.0, 0.0, 0.0, 0.001 * k, 0.0, 0.1, 0.0, -9.8, 0.05 * (k // 5), 0.01 * k)
        msgs = _px4_like(s)
        if k % 5 == 0:
            msgs.insert(0, codec.attitude_target_message(s))
        out.extend(x for m in _wire(msgs) if (x := asm.add(m)) is not None)
    assert len(out) == 100 and asm.late == 0
    assert [round(x.time_s, 6) for x in out] == [round(10.0 + 0.004 * k, 6) for k in range(100)]  # the IMU's microseconds
    assert out[7].reference_pitch_rad == pytest.approx(0.05, abs=1e-6)  # the setpoint of k = 5, still fresh
    assert out[42].u_pitch_nm == pytest.approx(0.42, abs=1e-6) and out[42].accel_x_m_s2 == pytest.approx(0.1)
    assert asm.unjoined == {"HIGHRES_IMU": 0, "ATTITUDE_TARGET": 0, "ACTUATOR_CONTROL_TARGET": 0}


def test_missing_and_stale_streams_leave_their_fields_nan_and_are_counted():
    asm = codec.SampleAssembler(target_max_age_s=0.1)
    s0 = ImuSample(1.0, 0.1, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, -9.8, 0.05, 0.01)
    assert [asm.add(m) for m in _wire([codec.attitude_target_message(s0)])] == [None]
    only_attitude = [asm.add(m) for m in _wire([codec.attitude_message(dataclasses.replace(s0, time_s=1.05))])][-1]
    assert only_attitude is not None and only_attitude.has_reference and not only_attitude.has_control and not only_attitude.has_accel
    assert only_attitude.time_s == pytest.approx(1.05) and only_attitude.gyro_y_rad_s == pytest.approx(0.2)
    stale = [asm.add(m) for m in _wire([codec.attitude_message(dataclasses.replace(s0, time_s=1.2))])][-1]
    assert not stale.has_reference  # 200 ms old: no longer the setpoint in force
    assert asm.unjoined == {"HIGHRES_IMU": 2, "ATTITUDE_TARGET": 1, "ACTUATOR_CONTROL_TARGET": 2}
    assert stale.is_valid() and not stale.is_finite()


def test_a_gap_in_the_streams_is_no_error():
    asm = codec.SampleAssembler()
    times = [0.0, 0.004, 0.008, 0.130, 0.134]  # a 122 ms gap, as in real logs
    got = []
    for t in times:
        s = ImuSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8, 0.0, 0.0)
        got.extend(x for m in _wire(_px4_like(s)) if (x := asm.add(m)) is not None)
    assert [round(x.time_s, 6) for x in got] == times and asm.late == 0


def test_assembler_filters_by_source():
    sample, alt = next(_vehicle_steps(1))
    asm = codec.SampleAssembler(system_id=1, component_id=1)
    assert all(asm.add(m) is None for m in _wire(codec.sample_messages(sample, alt), component_id=191))
    assert asm.samples == 0


def test_all_messages_of_a_step_carry_the_sample_time():
    sample = ImuSample(1.234, 0.1, 0.01, -0.02, 0.1, 0.2, 0.3, 0.0, 0.0, -9.81, 0.17, 0.05)
    imu, tgt, act, att = _wire(codec.sample_messages(sample, 1.5))
    assert imu.time_usec == act.time_usec == 1_234_000
    assert att.time_boot_ms == tgt.time_boot_ms == 1234
    aos = _wire([codec.actuator_output_status_message(1_234_000, [500.0, 501.0, 502.0, 503.0])])[0]
    assert aos.time_usec == 1_234_000 and aos.active == 0b1111 and list(aos.actuator[:5]) == [500.0, 501.0, 502.0, 503.0, 0.0]


def test_message_contents_follow_the_documented_mapping():
    sample = ImuSample(0.5, 0.1, 0.01, -0.02, 0.1, 0.2, 0.3, 0.4, 0.5, -9.81, math.radians(10), 0.05)
    imu, tgt, act, att = _wire(codec.sample_messages(sample, 10.0))
    assert [m.get_type() for m in _wire(codec.sample_messages(dataclasses.replace(sample, reference_pitch_rad=math.nan, u_pitch_nm=math.nan)))] == ["HIGHRES_IMU", "ATTITUDE"]
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx((0.1, 0.2, 0.3), abs=1e-7)
    assert (imu.xgyro, imu.ygyro, imu.zgyro) == (att.rollspeed, att.pitchspeed, att.yawspeed)
    assert imu.fields_updated == 0x3F | mavlink.HIGHRES_IMU_UPDATED_ABS_PRESSURE | mavlink.HIGHRES_IMU_UPDATED_PRESSURE_ALT
    assert imu.pressure_alt == pytest.approx(10.0) and imu.abs_pressure == pytest.approx(1012.05, abs=0.05)  # ISA, 10 m
    assert tgt.type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE == 0
    assert act.group_mlx == 0 and act.controls[1] == pytest.approx(0.05 / PITCH_MOMENT_SCALE_NM)
    assert all(math.isnan(c) for i, c in enumerate(act.controls) if i != 1)
    no_baro = _wire([codec.highres_imu_message(sample)])[0]
    assert no_baro.fields_updated == 0x3F


def test_out_of_range_values_pack_as_infinity_not_an_error():
    sample = ImuSample(0.0, 1e39, 0.0, 0.0, -1e300, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    *_, att = _wire(codec.sample_messages(sample))
    assert att.pitch == math.inf and att.rollspeed == -math.inf


@pytest.mark.parametrize("pitch_deg, roll_deg, yaw_deg", [(10.0, 0.0, 0.0), (-8.0, 1.5, 30.0), (2.0, -3.0, -170.0)])
def test_correction_roundtrip_is_what_the_firmware_decodes(pitch_deg, roll_deg, yaw_deg):
    p, r, y = (math.radians(v) for v in (pitch_deg, roll_deg, yaw_deg))
    msg = _wire([codec.correction_message(1_500_000, p, r, y, quality=87)], component_id=codec.COMPANION_COMPONENT_ID)[0]
    corr = codec.decode_correction(msg)
    assert corr == codec.Correction(time_usec=1_500_000, pitch_rad=correction_roundtrip(p, r, y), quality=87)
    assert corr.stamp_s == 1.5 and corr.usable
    assert msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_NAIVE
    assert (msg.frame_id, msg.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert all(math.isnan(v) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
    assert math.isnan(msg.pose_covariance[0]) and math.isnan(msg.velocity_covariance[0])


def test_correction_stamp_equals_the_quantized_sample_time():
    for sample, _ in _vehicle_steps(50):
        q = quantize_sample(sample)
        corr = codec.decode_correction(_wire([codec.correction_message(codec.time_usec_of(sample), q.pitch_rad)])[0])
        assert corr.stamp_s == q.time_s


def test_failed_quality_is_not_usable():
    corr = codec.decode_correction(codec.correction_message(0, 0.1, quality=-1))
    assert not corr.usable


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"time_usec": -1}, "time_usec"),
        ({"time_usec": 1.5}, "time_usec"),
        ({"quality": 101}, "quality"),
        ({"pitch_rad": math.nan}, "finite"),
    ],
)
def test_correction_message_validates(kwargs, match):
    args = {"time_usec": 0, "pitch_rad": 0.1} | kwargs
    with pytest.raises(ValueError, match=match):
        codec.correction_message(**args)


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)])
def test_decode_rejects_unusable_quaternions(q):
    msg = codec.correction_message(0, 0.1)
    msg.q = list(q)
    with pytest.raises(ValueError):
        codec.decode_correction(msg)


def test_decode_rejects_other_messages():
    with pytest.raises(ValueError, match="ODOMETRY"):
        codec.decode_correction(codec.attitude_message(ImuSample(*([0.0] * 12))))


def test_u_pitch_travels_through_the_normalised_control():
    u = np.linspace(-0.9, 0.9, 7)
    for v in u:
        s = ImuSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(v))
        act = _wire([codec.actuator_control_target_message(s)])[0]
        assert act.controls[1] * PITCH_MOMENT_SCALE_NM == quantize_sample(s).u_pitch_nm


def test_assembler_starts_afresh_when_the_autopilot_restarts():
    steps = list(_vehicle_steps(4))
    asm = codec.SampleAssembler(system_id=1, component_id=1)
    late = dataclasses.replace(steps[0][0], time_s=5.0)  # a step at 5 s, then the clock begins again
    assert [asm.add(m) for m in _wire(codec.sample_messages(late, 0.0))][-1] is not None
    # the new clock is taken once three samples in a row agree on it
    got = [[asm.add(m) for m in _wire(codec.sample_messages(*step))][-1] for step in steps[:3]]
    assert got[:2] == [None, None] and got[2] == quantize_sample(steps[2][0])
    assert (asm.restarts, asm.off_timeline, asm.late) == (1, 2, 0)
    # a small step back is a late attitude, not a restart
    assert all(asm.add(m) is None for m in _wire(codec.sample_messages(*steps[1])))
    assert (asm.restarts, asm.late) == (1, 1)


def _attitude(t_s: float, pitch: float = 0.1):
    return _wire([codec.attitude_message(ImuSample(t_s, pitch, 0.0, 0.0, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan, math.nan))])[0]


def test_one_sample_off_the_time_line_is_an_outlier_not_a_restart():
    """A forged or corrupted stamp, 100 s ahead or 50 s back, between the stream's own samples:
    dropped and counted, the time line goes on, nothing restarts."""
    asm = codec.SampleAssembler()
    taken = [asm.add(_attitude(60.0 + 0.001 * k)) for k in range(5)]
    assert all(s is not None for s in taken)
    for forged in (160.0, 10.0, 160.0, 160.001):  # interleaved with real samples: never three in a row
        assert asm.add(_attitude(forged)) is None
        assert asm.add(_attitude(60.0 + 0.001 * (5 + asm.samples))) is not None
    assert (asm.restarts, asm.jumps, asm.off_timeline, asm.late) == (0, 0, 4, 0)


def test_a_gap_of_more_than_a_second_is_taken_after_three_consistent_samples():
    asm = codec.SampleAssembler()
    assert asm.add(_attitude(1.0)) is not None
    got = [asm.add(_attitude(t)) for t in (4.0, 4.001, 4.002, 4.003)]
    assert [g is not None for g in got] == [False, False, True, True]
    assert (asm.jumps, asm.restarts, asm.off_timeline) == (1, 0, 2)


