"""The held-out IMU suite: its flights, its scoring, its command line."""

from __future__ import annotations

import io

import pytest

from aftc_companion.apps import cli
from aftc_companion.core.faults import IMU_CHANNELS
from aftc_companion.research.holdout_imu import IMU_KINDS, _summarise, holdout_imu_config, run_holdout_imu_suite


def test_the_flights_are_deterministic_and_span_every_channel_and_imu():
    assert holdout_imu_config("hard_over", 3, 3) == holdout_imu_config("hard_over", 3, 3)
    assert holdout_imu_config("hard_over", 3, 3).seed != holdout_imu_config("hard_over", 3, 1).seed
    faults = [holdout_imu_config(k, i, 3).faults[0] for k in IMU_KINDS[1:] for i in range(40)]
    assert {f.sensor for f in faults} == set(IMU_CHANNELS) and {f.imu for f in faults} == {0, 1, 2}
    assert all(3.0 <= f.t_s <= 8.0 for f in faults)
    assert holdout_imu_config("normal", 0, 1).faults == ()
    seeds = {holdout_imu_config(k, i, n).seed for k in IMU_KINDS for i in range(40) for n in (1, 3)}
    assert len(seeds) == len(IMU_KINDS) * 80 and min(seeds) >= 400_000 and max(seeds) < 500_000  # below the harm suite's


def test_the_scoring_counts_class_isolation_delay_and_px4_apart():
    fault = {"kind": "hard_over", "size": 2.0, "t_s": 5.0, "sensor": "gyro_y", "imu": 1}
    runs = [
        {"fault": fault, "detections": [{"t_s": 5.3, "kind": "hard_over", "size_est": 1.9, "sensor": "gyro_y", "imu": 1}], "px4": {"t_s": 6.0, "imu": 1}, "unreported": []},
        {"fault": fault, "detections": [{"t_s": 5.5, "kind": "drift", "size_est": 1.0, "sensor": "gyro_y", "imu": 2}], "px4": None, "unreported": []},
        {"fault": fault, "detections": [{"t_s": 4.0, "kind": "outlier", "size_est": 1.0, "sensor": "accel_x", "imu": 0}], "px4": None, "unreported": []},
        {"fault": fault, "detections": [], "px4": {"t_s": 9.0, "imu": -2}, "unreported": []},
    ]
    row = _summarise(3, "hard_over", runs)
    assert row["accuracy_pct"] == 25.0 and row["isolation_pct"] == 25.0 and row["detected_pct"] == 50.0 and row["early_pct"] == 25.0
    assert row["delay_median_s"] == pytest.approx(0.4) and row["size_error_median_pct"] == pytest.approx(5.0)
    assert row["px4_caught_pct"] == 25.0 and row["px4_imu_named_pct"] == 25.0 and row["px4_delay_median_s"] == pytest.approx(1.0)
    clean = _summarise(3, "normal", [{"fault": None, "detections": [], "px4": None, "unreported": [{}]}, {"fault": None, "detections": [{"t_s": 1.0}], "px4": None, "unreported": []}])
    assert clean["false_alarm_pct"] == 50.0 and clean["unreported"] == 1


def test_a_small_suite_flies_and_prints_its_table():
    out = io.StringIO()
    doc = run_holdout_imu_suite(runs=1, workers=1, imus=(3,), out=out)
    text = out.getvalue()
    assert "3 IMUs" in text and "fault-free" in text and "PX4" in text
    assert len(doc["runs"]) == len(IMU_KINDS) and {r["fault"] for r in doc["rows"]} == set(IMU_KINDS)
    stuck = next(r for r in doc["rows"] if r["fault"] == "stuck")
    assert stuck["isolation_pct"] == 100.0  # a stuck channel names itself


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["evaluate", "--suite", "holdout-imu", "--methods", "paper"], "--methods/--rate-hz"),
        (["evaluate", "--suite", "holdout-imu", "--rate-hz", "100"], "--methods/--rate-hz"),
        (["evaluate", "--suite", "holdout", "--imus", "3"], "only with --suite endurance or holdout-imu"),
    ],
)
def test_the_options_it_does_not_take_are_refused(argv, needle, capsys):
    with pytest.raises(SystemExit):
        cli.main(argv)
    assert needle in capsys.readouterr().err
