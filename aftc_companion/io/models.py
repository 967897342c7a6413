"""The shipped models and how a method's set is loaded.

The models are package data (``aftc_companion.models``, the repository's top-level
``models/``), found through :mod:`importlib.resources`, so an installed wheel carries them;
``$AFTC_MODELS_DIR`` or an explicit directory overrides them. Every file is checked against
its manifest (:func:`~aftc_companion.io.artifacts.load_artifact`).
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from aftc_companion.core.diagnosis import DiagnoserModels, Method
from aftc_companion.core.feature_sets import feature_names
from aftc_companion.io.artifacts import load_artifact

__all__ = ["MODELS_ENV", "default_models_dir", "load_models", "model_names"]

#: Environment variable naming a models directory to use instead of the shipped one.
MODELS_ENV = "AFTC_MODELS_DIR"


def default_models_dir() -> Path:
    """``$AFTC_MODELS_DIR``, or the shipped models installed with the package."""
    env = os.environ.get(MODELS_ENV)
    if env:
        return Path(env)
    return Path(str(resources.files("aftc_companion.models")))


def model_names(method: Method | str) -> dict[str, str]:
    """Artifact names of a method's models, by role (classifier, and the paper's identifiers)."""
    fs = Method(method).feature_set.value
    names = {"classifier": f"{fs}_classifier"}
    if Method(method) is not Method.OURS:
        names |= {"hard_over": "paper_hard_over", "slow_varying": "paper_slow_varying"}
    return names


def load_models(method: Method | str = Method.OURS, directory: str | Path | None = None, *, cache: str = "read") -> DiagnoserModels:
    """Load a method's models (checked against their manifests and the method's feature schema);
    ``cache`` as :func:`~aftc_companion.io.artifacts.load_artifact`'s (``write``: the warm-up)."""
    directory = default_models_dir() if directory is None else Path(directory)
    names = feature_names(Method(method).feature_set)
    loaded, manifests = {}, {}
    for role, name in model_names(method).items():
        loaded[role], manifests[role] = load_artifact(directory, name, expected_feature_names=list(names), cache=cache)
    return DiagnoserModels(classifier=loaded["classifier"], feature_names=names, hard_over=loaded.get("hard_over"), slow_varying=loaded.get("slow_varying"), manifests=manifests)
