"""What a campaign's worker holds: the models, loaded once per worker process or thread.

Shared by the executor (:mod:`.jobs`) and its Dask side (:mod:`.dask_executor`), which both
fill it; jobs read it through :func:`worker_models`.
"""

from __future__ import annotations

import threading

from aftc_companion.core.diagnosis import DiagnoserModels, Method
from aftc_companion.io.models import load_models

__all__ = ["CampaignError", "load_all", "set_plugin_dir", "worker_models"]

#: the models of this process (local pool, in process), or the directory a Dask plugin wrote
_WORKER: dict = {}
#: the models of this thread, on a Dask worker
_THREAD = threading.local()


class CampaignError(RuntimeError):
    """A campaign cannot run on the executor asked for (no ``distributed``, no scheduler)."""


def load_all(models_dir) -> dict[Method, DiagnoserModels]:
    """Every method's models from ``models_dir`` (None: the shipped ones)."""
    return {m: load_models(m, models_dir) for m in Method}


def load_into_process(models_dir) -> None:
    """Load the models for this process's jobs (a pool worker's initializer)."""
    _WORKER["models"] = load_all(models_dir)


def set_plugin_dir(directory: str | None) -> None:
    """Point this worker's jobs at the model files a Dask plugin wrote (None: forget them)."""
    if directory is None:
        _WORKER.pop("plugin_dir", None)
    else:
        _WORKER["plugin_dir"] = directory


def worker_models() -> dict[Method, DiagnoserModels]:
    """The models of this worker, by method (of this thread, on a Dask worker: a forest
    runtime keeps scratch buffers, so two threads must not share one)."""
    directory = _WORKER.get("plugin_dir")
    if directory is None:
        try:
            return _WORKER["models"]
        except KeyError:
            raise CampaignError("no models in this worker: run the job through run_jobs") from None
    models = getattr(_THREAD, "models", None)
    if models is None or getattr(_THREAD, "directory", None) != directory:
        models = _THREAD.models = load_all(directory)
        _THREAD.directory = directory
    return models
