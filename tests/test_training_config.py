"""aftc train's committed configuration and its reproducibility: a forest grown by warm start
(for the progress bar) equals one fit, and a fixed stamp makes the manifest a function of
its inputs."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

from aftc_companion.apps.cli import main
from aftc_companion.research.forest_compiler import compile_forest, save_forest
from aftc_companion.research.training import Dataset, _fit_forest, fit_classifier, fit_regressor, load_training_config

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "models" / "training.toml"


def test_the_committed_configuration_is_the_one_the_shipped_models_were_built_with():
    cfg = load_training_config(CONFIG)
    assert [m.name for m in cfg.models] == ["paper_classifier", "paper_hard_over", "paper_slow_varying", "witness_classifier"]
    for spec in cfg.models:
        manifest = json.loads((ROOT / "models" / f"{spec.name}.manifest.json").read_text())
        assert (manifest["n_estimators"], manifest["max_features"], manifest["task"]) == (spec.n_estimators, spec.max_features, spec.task)
        assert manifest["training"]["seed"] == cfg.seed
        assert manifest["training"].get("min_samples_leaf", 1) == spec.min_samples_leaf
    wit = json.loads((ROOT / "models" / "witness_classifier.manifest.json").read_text())["training"]
    assert (wit["runs_per_class"], wit["normal_runs"], wit["noise_scales"]) == (cfg.witness.runs_per_class, cfg.witness.normal_runs, list(cfg.witness.noise_scales))
    assert cfg.stamp(environ={}) == cfg.created_utc is not None
    assert cfg.stamp(environ={"SOURCE_DATE_EPOCH": "86400"}) == datetime(1970, 1, 2, tzinfo=timezone.utc)


def _data(task):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(150, 8))
    y = (X[:, 0] > 0).astype(int) + 2 * (X[:, 1] > 0.7) if task == "classifier" else X[:, 0] + 0.1 * X[:, 2]
    return Dataset(X, y, tuple(f"f{i}" for i in range(8)), {})


@pytest.mark.parametrize("task", ["classifier", "regressor"])
def test_a_forest_grown_in_steps_equals_one_fit(task):
    from sklearn.ensemble import RandomForestClassifier, RandomForestRegressor

    ds = _data(task)
    cls = RandomForestClassifier if task == "classifier" else RandomForestRegressor
    one = cls(n_estimators=23, max_features=3, oob_score=True, random_state=5, n_jobs=2).fit(ds.X, ds.y)
    fit = fit_classifier if task == "classifier" else fit_regressor
    stepped = fit(ds, 23, 3, seed=5, n_jobs=2)
    assert len(stepped.estimators_) == 23 and not stepped.warm_start
    assert compile_forest(stepped) == compile_forest(one)
    assert stepped.oob_score_ == one.oob_score_


def test_the_bar_counts_every_tree():
    from sklearn.ensemble import RandomForestRegressor

    class Bar:
        n = 0
        seen: list = []

        def refresh(self):
            self.seen.append(self.n)

    bar = Bar()
    _fit_forest(RandomForestRegressor(n_estimators=45, oob_score=True, random_state=0), _data("regressor").X, _data("regressor").y, bar, chunks=20)
    assert bar.seen == [*range(3, 45, 3), 45]


def test_a_fixed_stamp_gives_byte_identical_artifacts(tmp_path):
    ds = _data("regressor")
    model = fit_regressor(ds, 30, 3)
    stamp = datetime(2026, 12, 15, tzinfo=timezone.utc)
    for d in ("a", "b"):
        save_forest(tmp_path / d, "m", model, feature_names=list(ds.feature_names), training={"seed": 0}, compress=True, created_utc=stamp)
    for name in ("m.onnx.gz", "m.manifest.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert json.loads((tmp_path / "a" / "m.manifest.json").read_text())["created_utc"].startswith("2026-12-15T00:00:00")


def test_train_refuses_a_bad_configuration_in_one_line(tmp_path, capsys):
    bad = tmp_path / "t.toml"
    bad.write_text(CONFIG.read_text().replace("n_estimators = 136", "n_estimators = 0"))
    with pytest.raises(SystemExit) as exc:
        main(["train", "--out", str(tmp_path / "out"), "--config", str(bad)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "models.1.n_estimators" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
