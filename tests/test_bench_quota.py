"""``aftc bench``'s calibration and its slow computer: the reference workload is deterministic and
every run's JSON carries it; ``bench daemon`` under a CPU quota runs and reports the quota and
its counters (skipped with the harness's reason where no quota can be set); the options are
checked before any work. Nothing here asserts a timing."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from aftc_companion.apps import cli
from aftc_companion.io import cpu_quota
from aftc_companion.research import bench
from aftc_companion.research.calibration import CALIBRATION_VERSION, Calibration, _reference_run, measure_calibration
from sitl_shim.mavlink.config import MavlinkVehicleConfig

QUOTA_SHARE = 0.5  # of one core: a slow computer that still keeps up
FLIGHT_S = 2.0  # seconds of real-time flight (the bench's least is 1)
CAL = Calibration(cal_s=1e-5, min_s=1e-5, max_s=2e-5, iqr_s=1e-6, repeats=3, steps=10, total_s=0.1)  # a made-up yardstick: 10 us


def test_the_reference_workload_is_deterministic_and_its_unit_converts():
    assert _reference_run(500) == _reference_run(500)
    assert CAL.ratio(1e-3) == pytest.approx(100.0)
    assert CAL.per_sample(0.15, 1000.0) == pytest.approx(15.0)  # 0.15 ms of CPU a sample = 15 steps of 10 us
    assert CAL.text(1e-3) == " = 100 cal" and CAL.text(None) == "" and CAL.text(math.nan) == ""
    assert CAL.share_text(0.15, 1000.0) == " = 15 cal per sample"
    assert CAL.text(0.3) == " = 30,000 cal"
    assert CAL.spread_pct == pytest.approx(10.0)


def test_a_quick_calibration_reports_its_median_and_spread():
    cal = measure_calibration(quick=True)
    doc = cal.as_dict()
    assert doc["version"] == CALIBRATION_VERSION and doc["repeats"] == 3
    assert 0 < doc["min_us"] <= doc["cal_us"] <= doc["max_us"] and doc["spread_pct"] >= 0
    assert cal.line().startswith("calibration: ")


def test_bench_cli_prints_help_in_cal_and_the_json_carries_the_calibration(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "cli", "--quick", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["calibration"]) >= {"cal_us", "spread_pct", "repeats", "steps_per_repeat", "version"}
    assert doc["cli"]["help_cal"] == pytest.approx(doc["cli"]["help_s"] / (doc["calibration"]["cal_us"] * 1e-6))
    text = capsys.readouterr().out
    assert "calibration: one reference step" in text and "aftc --help: median" in text and " cal over 5" in text and "[goal <= 0.3" in text


def test_the_bench_knows_the_vehicles_correction_age():
    assert bench.VEHICLE_CORRECTION_MAX_AGE_MS == MavlinkVehicleConfig().correction_max_age_ms


def test_bench_daemon_under_a_quota_reports_the_quota_and_its_counters(capsys):
    reason = cpu_quota.quota_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    run = bench.bench_daemon(FLIGHT_S, "px4", 250.0, cal=CAL, cpu_quota=QUOTA_SHARE)
    json.dumps(run, allow_nan=True)  # the JSON the bench writes
    quota = run["quota"]
    assert quota["share"] == QUOTA_SHARE and quota["period_ms"] == 10.0 and quota["quota_ms"] == 5.0 and quota["worst_stall_ms"] == 5.0
    assert quota["worst_stall_cal"] == pytest.approx(500.0)
    assert quota["cgroup_version"] in (1, 2)
    for phase in ("loading", "serving", "whole"):
        assert set(quota[phase]) == {"nr_periods", "nr_throttled", "throttled_s", "usage_s"}
    assert quota["whole"]["nr_periods"] == quota["loading"]["nr_periods"] + quota["serving"]["nr_periods"] > 0
    assert run["steps"] > 0 and 0 <= run["fresh_pct"] <= 100 and run["steps_flown"] <= run["steps"]
    for key in ("latency_p50_ms", "latency_p99_ms", "latency_max_ms", "latency_p99_cal", "cpu_pct", "cpu_cal_per_sample", "peak_rss_mb", "ready_s"):
        assert key in run
    text = capsys.readouterr().out
    assert "under a CPU quota of 50 % of one core (5 ms of CPU per 10 ms period" in text
    assert "the quota while serving: " in text and "up to 5 ms = 500 cal (period - quota)" in text
    assert "daemon cpu" in text and "[goal" not in text  # the free machine's goals are not held against a slow one


def test_without_a_quota_the_daemon_run_is_skipped_with_the_reason(monkeypatch, capsys):
    monkeypatch.setattr(cpu_quota, "_mounts", lambda: [])  # no cgroup file system: nothing is started
    run = bench.bench_daemon(FLIGHT_S, "px4", 250.0, cal=CAL, cpu_quota=QUOTA_SHARE)
    assert run["skipped"].startswith("no CPU quota here: ")
    assert run["quota"]["share"] == QUOTA_SHARE
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and "skipped, no CPU quota here" in lines[0]


def test_the_daemon_section_skips_its_quota_runs_in_one_line(monkeypatch, capsys):
    monkeypatch.setattr(cpu_quota, "quota_unavailable_reason", lambda: "no CPU quota here: a test")
    args = argparse.Namespace(cpu_quota=QUOTA_SHARE, quota_period_ms=None, rate_hz=None)
    doc = bench._bench_daemon_section(args, FLIGHT_S, CAL, with_quota_runs=False)
    assert doc == {"quota_skipped": "no CPU quota here: a test"}
    assert capsys.readouterr().out.strip() == "daemon under a CPU quota: skipped, no CPU quota here: a test"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["bench", "daemon", "--cpu-quota", "0"], "argument --cpu-quota"),
        (["bench", "daemon", "--cpu-quota", "1.5"], "argument --cpu-quota"),
        (["bench", "daemon", "--cpu-quota", "0.05", "--quota-period-ms", "10"], "argument --cpu-quota: a share of 0.05 at a 10 ms period is 0.5 ms of CPU"),
        (["bench", "daemon", "--quota-period-ms", "20"], "argument --quota-period-ms: only with --cpu-quota"),
        (["bench", "daemon", "--quota-runs", "--cpu-quota", "0.5"], "argument --quota-runs: not with --cpu-quota"),
        (["bench", "daemon", "--rate-hz", "20"], "argument --rate-hz"),
        (["bench", "cli", "--cpu-quota", "0.5"], "argument --cpu-quota: only with the daemon section (or all)"),
    ],
)
def test_bad_quota_options_are_refused_before_any_work(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err
