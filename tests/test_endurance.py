"""The endurance suite (issue 23): its flights, its figures, and a flight re-flown alone."""

from __future__ import annotations

import io
import json
import math

import pytest

from aftc_companion.apps.cli import main
from sitl_shim.params import PlantParams
from aftc_companion.research.endurance import (
    ENDURANCE_SEED_BASE,
    MAX_FLIGHTS,
    endurance_config,
    poisson_upper,
    run_endurance_suite,
    summarise,
)

DEG = math.pi / 180.0


def test_flights_are_deterministic_distinct_and_span_the_envelope():
    a, b = endurance_config(7, "px4"), endurance_config(7, "px4")
    assert a == b and a.seed == ENDURANCE_SEED_BASE + 7
    assert endurance_config(8, "px4") != a
    configs = [endurance_config(i, "px4") for i in range(40)]
    refs = [r for c in configs for r in c.reference]
    assert max(abs(r.pitch_rad) for r in refs) > 20 * DEG and max(abs(r.roll_rad) for r in refs) > 20 * DEG  # aggressive steps on both axes
    assert len({c.sim.px4.turbulence_moment_nm for c in configs}) == 40  # each flight its own turbulence
    nominal = PlantParams().thrust_coeff_n_s2
    thrusts = [c.sim.plant.thrust_coeff_n_s2 / nominal for c in configs]
    assert 0.85 <= min(thrusts) < 0.9 and max(thrusts) <= 1.0  # batteries sagged by up to 15 %
    faulty = [c for c in configs if c.faults]
    assert 2 <= len(faulty) <= 16 and all(30.0 <= c.faults[0].t_s <= c.duration_s - 30.0 for c in faulty)
    paper = endurance_config(7, "paper")
    assert all(r.roll_rad == 0.0 for r in paper.reference) and [r.pitch_rad for r in paper.reference if r.pitch_rad]  # the paper's LADRC flies pitch only
    assert paper.faults == a.faults and paper.gusts == a.gusts
    with pytest.raises(ValueError, match="numbered"):
        endurance_config(MAX_FLIGHTS)


def test_the_upper_bound_is_poissons():
    assert poisson_upper(0, 100.0) == pytest.approx(2.9957 / 100, rel=1e-4)  # 3 / T: no alarm in 100 h is < 0.03 per hour
    assert poisson_upper(0, 20.0) == pytest.approx(0.1498, rel=1e-3)
    assert poisson_upper(3, 10.0) == pytest.approx(0.7754, rel=1e-3)


def _flight(i, fault=None, detections=(), duration_s=300.0):
    return {"flight": i, "seed": ENDURANCE_SEED_BASE + i, "profile": "px4", "rate_hz": 250.0, "duration_s": duration_s, "fault": fault, "detections": list(detections), "unreported": {}, "cpu_s": 1.0}


def _det(kind, t_s, withdrawn=None):
    return {"t_s": t_s, "kind": kind, "size_est": 1.0, "withdrawn": withdrawn}


def test_a_false_alarm_is_a_fault_detection_in_fault_free_time_and_the_power_is_counted():
    flights = [
        _flight(0),
        _flight(1, detections=[_det("slow_varying", 100.0), _det("normal", 100.3, withdrawn="slow_varying")]),
        _flight(2, fault={"kind": "hard_over", "t_s": 200.0}, detections=[_det("outlier", 50.0), _det("hard_over", 200.004)]),
        _flight(3, fault={"kind": "stuck", "t_s": 150.0}, detections=[_det("unknown", 150.5)]),
    ]
    doc = summarise(flights)
    assert doc["false_alarms"] == 2 and doc["fault_free_hours"] == pytest.approx((300 + 300 + 200 + 150) / 3600)
    assert doc["by_kind"]["slow_varying"]["alarms"] == 1 and doc["by_kind"]["outlier"]["alarms"] == 1
    assert [a["withdrawn_later"] for a in doc["alarms"]] == [True, False]
    assert "--endurance-flight 1 " in doc["alarms"][0]["reflow"]
    assert doc["detection"] == {"hard_over": {"flights": 1, "detected": 1, "detected_pct": 100.0, "detected_ever": 1}, "stuck": {"flights": 1, "detected": 0, "detected_pct": 0.0, "detected_ever": 0}}
    assert [(f["flight"], (f["first_detection"] or {}).get("kind")) for f in doc["faults"]] == [(2, "hard_over"), (3, "unknown")]


def test_a_short_campaign_runs_and_each_flight_can_be_flown_again_alone(tmp_path):
    """Three one-minute flights of the px4 profile in process; flight 2's detections again
    through `aftc simulate --endurance-flight 2`, the command its alarm rows name."""
    out = io.StringIO()
    doc = run_endurance_suite(3 * 60 / 3600, profile="px4", workers=1, out=out, flight_s=60.0, progress=False)
    assert doc["flights"] == 3 and doc["flight_hours"] == pytest.approx(3 / 60)
    assert doc["flight_hours_per_wall_hour"] > 0 and "false alarms" in out.getvalue()
    first = run_endurance_suite(60 / 3600, profile="px4", workers=1, out=io.StringIO(), flight_s=60.0, progress=False)
    assert first["false_alarms"] == 0 or first["alarms"][0]["flight"] == 0
    path = tmp_path / "flight.json"
    assert main(["simulate", "--controller", "aftc", "--profile", "px4", "--endurance-flight", "2", "--duration", "60", "--json", str(path)]) == 0
    alone = json.loads(path.read_text())
    config = endurance_config(2, "px4", duration_s=60.0)
    assert alone["seed"] == config.seed and alone["faults"] == [f.to_json() for f in config.faults]
    from aftc_companion.research.endurance import _flight as fly

    assert alone["detections"] == fly((2, "px4", None, None, 60.0))["detections"]


def test_an_interrupted_campaign_resumes_from_its_rows_file(tmp_path):
    """Each flight's row lands in the rows file as it is flown; a campaign that finds some of its
    flights there flies only the others, and sums to the campaign flown at once."""
    rows = tmp_path / "rows.jsonl"
    part = run_endurance_suite(2 * 60 / 3600, profile="px4", workers=1, out=io.StringIO(), flight_s=60.0, progress=False, rows=rows)
    assert part["resumed_flights"] == 0 and len(rows.read_text().splitlines()) == 2
    rows.write_text(rows.read_text() + '{"flight": 2, "torn', encoding="utf-8")  # the write the interruption cut
    out = io.StringIO()
    whole = run_endurance_suite(3 * 60 / 3600, profile="px4", workers=1, out=out, flight_s=60.0, progress=False, rows=rows)
    assert whole["resumed_flights"] == 2 and "resumed: 2 of the 3 flights" in out.getvalue() and "suite: 1 flights flown" in out.getvalue()
    at_once = run_endurance_suite(3 * 60 / 3600, profile="px4", workers=1, out=io.StringIO(), flight_s=60.0, progress=False)
    keep = ("flights", "flight_hours", "fault_free_hours", "false_alarms", "alarms", "detection", "faults", "unreported")
    assert {k: whole[k] for k in keep} == {k: at_once[k] for k in keep}
    other = run_endurance_suite(60 / 3600, profile="px4", imus=3, workers=1, out=io.StringIO(), flight_s=60.0, progress=False, rows=rows)
    assert other["resumed_flights"] == 0  # another campaign's rows are not this one's


@pytest.mark.parametrize(("argv", "needle"), [
    (["evaluate", "--suite", "paper", "--hours", "1"], "--hours: only with --suite endurance"),
    (["evaluate", "--suite", "paper", "--rows", "x.jsonl"], "--rows: only with --suite endurance"),
    (["evaluate", "--suite", "endurance", "--imus", "3"], "--imus: only with --profile px4"),
    (["evaluate", "--suite", "endurance", "--runs", "3"], "the endurance suite flies --hours"),
    (["simulate", "--endurance-flight", "3", "--seed", "4"], "--seed: not with --endurance-flight"),
])
def test_endurance_options_are_checked_before_any_work(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and needle in capsys.readouterr().err


def test_the_scaling_run_flies_the_same_flights_on_one_and_two_dask_workers():
    pytest.importorskip("distributed")
    from aftc_companion.research.endurance import run_dask_scaling

    out = io.StringIO()
    doc = run_dask_scaling(4 * 60 / 3600, "px4", out=out, flight_s=60.0)
    assert [r["workers"] for r in doc["rows"]] == [1, 2] and all(r["same_flights"] for r in doc["rows"])
    assert all(r["flight_hours_per_wall_hour"] > 0 for r in doc["rows"]) and "x the first" in out.getvalue()
