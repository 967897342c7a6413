"""The ``aftc simulate`` command-line contract."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from aftc_companion.apps.cli import main

REQUIRED_METRICS = {"settling_time_s", "fault_settling_time_s", "overshoot_pct", "steady_state_error_deg", "max_abs_error_deg", "iae_deg_s"}


def test_simulate_json_contract(tmp_path):
    out = tmp_path / "r.json"
    trace = tmp_path / "t.csv"
    rc = main(["simulate", "--fault", "hard_over:2@1.5", "--fault", "stuck:hold@2.5", "--seed", "3", "--json", str(out), "--trace", str(trace)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["controller"] == "pftc"
    assert doc["seed"] == 3
    assert doc["duration_s"] == 3.0
    assert doc["faults"] == [{"kind": "hard_over", "size": pytest.approx(2.0), "t_s": 1.5, "sensor": "pitch", "imu": None}, {"kind": "stuck", "size": None, "t_s": 2.5, "sensor": "pitch", "imu": None}]
    assert doc["detections"] == []
    assert REQUIRED_METRICS <= set(doc["metrics"])
    header = trace.read_text().splitlines()[0].split(",")
    assert "pitch_true_rad" in header and "leso_z3_rad_s2" in header
    assert len(trace.read_text().splitlines()) == 3001


def test_simulate_defaults_follow_the_paper(capsys):
    assert main(["simulate", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["reference"] == [{"t_s": 0.0, "pitch_deg": pytest.approx(10.0)}, {"t_s": 2.0, "pitch_deg": pytest.approx(8.0)}]
    assert doc["seed"] == 0 and doc["controller"] == "pftc" and doc["duration_s"] == 3.0


def test_reference_and_gust_options(capsys):
    assert main(["simulate", "--reference", "5@0,-3@1", "--gust", "0.01@0.5", "--duration", "2", "--noise-scale", "0", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["pitch_deg"] for r in doc["reference"]] == [pytest.approx(5.0), pytest.approx(-3.0)]
    assert doc["gusts"] == [{"t_s": 0.5, "moment_nm": 0.01}]
    assert doc["metrics"]["settling_time_s"] < 0.6


@pytest.mark.parametrize(
    "args, names",
    [
        (["--fault", "hard_over:2"], "--fault"),
        (["--fault", "wobble:1@1"], "--fault"),
        (["--reference", "10"], "--reference"),
        (["--reference", "100@0"], "--reference"),
        (["--gust", "0.01"], "--gust"),
        (["--duration", "0"], "--duration"),
        (["--duration", "abc"], "--duration"),
        (["--seed", "-3"], "--seed"),
        (["--controller", "mpc"], "--controller"),
        (["--method", "svm"], "--method"),
        (["--profile", "ardupilot"], "--profile"),
        (["--profile", "px4", "--rate-hz", "20"], "--rate-hz"),
        (["--rate-hz", "250"], "--rate-hz"),  # the paper profile is 1 kHz only
        (["--bogus"], "--bogus"),
    ],
)
def test_bad_arguments_one_line_exit_2(args, names):
    proc = subprocess.run([sys.executable, "-m", "aftc_companion.apps.cli", "simulate", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert names in lines[0]
    assert proc.stdout == ""


def test_simulate_aftc_fills_detections(capsys):
    assert main(["simulate", "--controller", "aftc", "--fault", "hard_over:2@1.5", "--seed", "4", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["controller"] == "aftc"
    (det,) = doc["detections"]
    assert {"t_s", "kind", "size_est"} <= set(det)
    assert det["kind"] == "hard_over" and det["t_s"] >= 1.5
    assert doc["metrics"]["steady_state_error_deg"] < 0.3


def test_simulate_px4_profile_json(capsys):
    assert main(["simulate", "--controller", "aftc", "--profile", "px4", "--rate-hz", "100", "--fault", "slow_varying:0.92@1.5", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["profile"], doc["rate_hz"]) == ("px4", 100.0)
    (det,) = doc["detections"]
    assert det["kind"] == "slow_varying" and 1.5 <= det["t_s"] <= 1.53 and abs(det["size_est"] - 0.92) < 0.01
