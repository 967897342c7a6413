"""aftc train's committed configuration and its reproducibility: the shipped manifests say what
the configuration says (and, slow, aftc train gives the shipped bytes), a forest grown by warm
start (for the progress bar) equals one fit, and a fixed stamp makes the manifest a function of
its inputs."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

from aftc_companion.apps.cli import main
from aftc_companion.research.forest_compiler import compile_forest, save_forest
from aftc_companion.research.training import (
    PAPER_CLASS_FAULTS,
    PAPER_FAULT_T_S,
    PAPER_GAIN_SIZES,
    PAPER_HARD_OVER_SIZES,
    PAPER_PER_CLASS,
    PAPER_PER_SIZE,
    Dataset,
    _fit_forest,
    fit_classifier,
    fit_regressor,
    load_training_config,
    train_default_models,
)

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "models" / "training.toml"


#: Our recipe's configuration keys (models/training.toml [witness]) by their manifest names.
WITNESS_MANIFEST_KEYS = {
    "runs_per_class": "runs_per_class",
    "normal_runs": "normal_runs",
    "normal_per_run": "normal_windows_per_run",
    "early_extra": "early_extra_windows_per_run",
    "onset_span": "onset_span_samples",
    "duration_s": "duration_s",
    "noise_scales": "noise_scales",
    "nominal_noise_share": "nominal_noise_share",
}


def _recipe(name: str, cfg) -> dict:
    """The manifest's training keys a model's recipe fixes (the configuration's, or Table 2's)."""
    if name == "witness_classifier":
        return {WITNESS_MANIFEST_KEYS[k]: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.witness.model_dump().items()}
    if name == "paper_classifier":
        return {"per_class": PAPER_PER_CLASS, "fault_t_s": PAPER_FAULT_T_S, "sizes": {k.label: v[1] for k, v in PAPER_CLASS_FAULTS.items()}}
    sizes = PAPER_HARD_OVER_SIZES if name == "paper_hard_over" else PAPER_GAIN_SIZES
    return {"sizes": list(sizes), "per_size": PAPER_PER_SIZE, "fault_t_s": PAPER_FAULT_T_S}


def test_the_shipped_manifests_training_sections_are_what_the_committed_configuration_says():
    cfg = load_training_config(CONFIG)
    assert set(WITNESS_MANIFEST_KEYS) == set(cfg.witness.model_dump())  # a new recipe key is checked too
    assert [m.name for m in cfg.models] == ["paper_classifier", "paper_hard_over", "paper_slow_varying", "witness_classifier"]
    for spec in cfg.models:
        manifest = json.loads((ROOT / "models" / f"{spec.name}.manifest.json").read_text())
        assert (manifest["n_estimators"], manifest["max_features"], manifest["task"]) == (spec.n_estimators, spec.max_features, spec.task)
        assert datetime.fromisoformat(manifest["created_utc"]) == cfg.created_utc
        training = dict(manifest["training"])
        oob_key = "oob_error" if spec.task == "classifier" else "oob_mse"
        oob, rows = training.pop(oob_key), training.pop("rows")
        assert 0 <= oob < 1 and rows > 0
        want = {"seed": cfg.seed, "n_estimators": spec.n_estimators, "max_features": spec.max_features, "min_samples_leaf": spec.min_samples_leaf, "sample_rate_hz": 1000.0, **_recipe(spec.name, cfg)}
        assert training == want, spec.name  # every key, none missing, none left over from older code
    assert cfg.stamp(environ={}) == cfg.created_utc is not None
    assert cfg.stamp(environ={"SOURCE_DATE_EPOCH": "86400"}) == datetime(1970, 1, 2, tzinfo=timezone.utc)


@pytest.mark.slow
def test_aftc_train_from_the_committed_configuration_gives_the_shipped_models(tmp_path):
    """The whole training (1-3 min on 2 cores): every file byte for byte the shipped one."""
    cfg = load_training_config(CONFIG)
    train_default_models(tmp_path, cfg, log=lambda *_: None)
    shipped = sorted(p.name for p in (ROOT / "models").iterdir() if p.name.endswith((".onnx.gz", ".manifest.json")))
    assert shipped == sorted(p.name for p in tmp_path.iterdir())
    assert len(shipped) == 2 * len(cfg.models)
    differ = [name for name in shipped if (tmp_path / name).read_bytes() != (ROOT / "models" / name).read_bytes()]
    assert not differ, f"aftc train gives other bytes than the shipped {differ}: rebuild with aftc train --out models --overwrite-shipped"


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
