"""`aftc evaluate --suite paper`: the JSON contract on a one-seed run, and Eq. 28."""

from __future__ import annotations

import io

import pytest

from aftc_companion.evaluate import PAPER, hybrid_accuracy, run_paper_suite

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
