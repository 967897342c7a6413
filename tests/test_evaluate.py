"""`aftc evaluate --suite paper|holdout`: the JSON contract on one-seed runs, Eq. 28, the held-out scenarios."""

from __future__ import annotations

import io

import pytest

from aftc_companion.research.evaluate import PAPER, hybrid_accuracy, run_paper_suite
from aftc_companion.research.holdout import HOLDOUT_SEED_BASE, holdout_config, run_holdout_suite

ROW_KEYS = {"table", "method", "fault", "size", "accuracy_pct", "time_delay_s", "paper_accuracy_pct", "paper_time_delay_s"}
SUMMARY_KEYS = {"hybrid_accuracy_pct", "fpr_pct", "precision_pct", "recall_pct", "fnr_pct", "identification_error_pct", "normal_false_alarm_pct", "aftc_settling_s"}


def test_hybrid_accuracy_weights_the_training_size():
    # Eq. 28: sigma = min(5 - 2, 2 - 1.275) / 3; 1.275 deg weighs exp(-4.5) of 2 deg
    acc = {1.275: 0.0, 2.0: 100.0, 3.0: 100.0, 4.0: 100.0, 5.0: 100.0}
    assert hybrid_accuracy(acc, "hard_over") == pytest.approx(100.0 / (1 + 0.011109 + 1.9e-4), rel=1e-3)
    assert hybrid_accuracy({s: 50.0 for s in acc}, "hard_over") == pytest.approx(50.0)


def test_one_seed_suite_has_the_contract_fields():
    out = io.StringIO()
    doc = run_paper_suite(runs=1, settle_runs=1, workers=1, methods=("ours",), out=out)
    assert doc["rows"] and all(ROW_KEYS <= set(r) for r in doc["rows"])
    tables = {r["table"] for r in doc["rows"]}
    assert {"3", "5", "6", "7"} <= tables
    assert SUMMARY_KEYS <= set(doc["summary"])
    assert set(doc["summary"]["aftc_settling_s"]["ours"]) >= {"fig10a", "S1", "S7"}
    text = out.getvalue()
    assert "Table 4" in text and f"{PAPER['table5']['paper'][2.0][0]:6.1f} |" in text


def test_holdout_scenarios_are_seeded_off_grid_and_disjoint():
    a, b = holdout_config("slow_varying", 3), holdout_config("slow_varying", 3)
    assert a == b
    onsets = [holdout_config("hard_over", i).faults[0].t_s for i in range(20)]
    assert len(set(onsets)) == 20 and all(1.2 <= t <= 3.0 for t in onsets)
    seeds = {holdout_config(k, i).seed for k in ("normal", "hard_over", "stuck") for i in range(50)}
    assert len(seeds) == 150 and min(seeds) >= HOLDOUT_SEED_BASE and max(seeds) < 10**6  # training seeds are >= 10**6
    assert holdout_config("normal", 0).faults == ()


def test_one_run_holdout_suite_reports_every_class():
    out = io.StringIO()
    doc = run_holdout_suite(runs=1, workers=1, out=out)
    assert doc["suite"] == "holdout" and [r["fault"] for r in doc["rows"]] == ["normal", "hard_over", "slow_varying", "stuck", "outlier"]
    assert {"false_alarm_pct", "withdrawn"} <= set(doc["rows"][0])
    assert all({"accuracy_pct", "early_pct", "time_delay_s", "time_delay_p90_s", "identification_error_pct"} <= set(r) for r in doc["rows"][1:])
    assert "Held-out scenarios" in out.getvalue()


def test_the_px4_profile_holdout_runs_beside_the_paper_profile():
    out = io.StringIO()
    doc = run_holdout_suite(runs=2, workers=1, out=out, profile="px4", rate_hz=100.0)
    assert [(r["profile"], r["rate_hz"]) for r in doc["rows"]] == [("px4", 100.0)] * 5 + [("paper", 1000.0)] * 5
    px4 = {r["fault"]: r for r in doc["rows"] if r["profile"] == "px4"}
    assert px4["normal"]["false_alarm_pct"] == 0.0
    assert all(px4[k]["accuracy_pct"] == 100.0 and px4[k]["hybrid_accuracy_pct"] == 100.0 for k in ("hard_over", "slow_varying", "stuck", "outlier"))
    assert all(px4[k]["time_delay_s"] <= 0.03 for k in ("hard_over", "slow_varying", "stuck", "outlier"))
    assert "px4 100 Hz" in out.getvalue() and "paper 1000 Hz" in out.getvalue()


def test_a_profile_changes_the_sensing_only():
    a, b = holdout_config("hard_over", 5), holdout_config("hard_over", 5, "px4", 250.0)
    assert (a.seed, a.faults, a.reference, a.gusts) == (b.seed, b.faults, b.reference, b.gusts)
    assert (a.sim.profile, b.sim.profile, b.sim.stream_rate_hz) == ("paper", "px4", 250.0)


def test_a_truncated_model_fails_the_pool_once_with_its_own_error(tmp_path):
    """A worker pool whose models cannot load once respawned its workers forever (hundreds of
    tracebacks, a hang): the models are loaded before the pool starts, and fail there, once."""
    import shutil
    import time

    from aftc_companion.core.forest import ModelArtifactError
    from aftc_companion.io.models import default_models_dir

    shutil.copytree(default_models_dir(), tmp_path / "models")
    gz = tmp_path / "models" / "witness_classifier.onnx.gz"
    gz.write_bytes(gz.read_bytes()[:1000])
    t0 = time.monotonic()
    with pytest.raises(ModelArtifactError):
        run_holdout_suite(runs=1, workers=2, models_dir=tmp_path / "models", out=io.StringIO())
    assert time.monotonic() - t0 < 60
