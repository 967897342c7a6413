"""Closed-loop campaigns on a pool of worker processes, each with the models loaded once."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable

from aftc_companion.core.diagnosis import DiagnoserModels, Method
from aftc_companion.io.models import load_models

__all__ = ["run_jobs", "worker_models"]

_WORKER: dict = {}


def _worker_init(models_dir) -> None:
    _WORKER["models"] = {m: load_models(m, models_dir) for m in Method}


def run_jobs(fn: Callable, jobs: Iterable, workers: int, models_dir=None) -> list:
    """``[fn(job) for job in jobs]`` on ``workers`` forked processes, each with the models
    loaded once (:func:`worker_models`); in process when ``workers`` is 1. The models are
    loaded in this process first, so that a bad model raises here, once
    (:class:`~aftc_companion.core.forest.ModelArtifactError`)."""
    jobs = list(jobs)
    if workers <= 1:
        _worker_init(models_dir)
        return [fn(j) for j in jobs]
    # load once here first: a corrupt or missing model fails once, with its own error, instead
    # of killing every worker the pool would then respawn, forever
    _worker_init(models_dir)
    _WORKER.clear()
    ctx = mp.get_context("fork")
    with ctx.Pool(workers, initializer=_worker_init, initargs=(models_dir,)) as pool:
        return pool.map(fn, jobs, chunksize=4)


def worker_models() -> dict[Method, DiagnoserModels]:
    """The models of this worker, by method."""
    return _WORKER["models"]
