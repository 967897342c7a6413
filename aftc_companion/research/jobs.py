"""One executor for every campaign: a local pool of forked processes, or a Dask cluster.

:func:`run_jobs` runs ``[fn(job) for job in jobs]`` in process (one worker), on a local pool
of forked worker processes (the default), or on a ``dask.distributed`` cluster when a
scheduler address is given (``aftc evaluate --scheduler tcp://HOST:8786``; the optional
``distributed`` extra). ``fn`` is a module-level function and each job a small picklable
value (names, seeds, sizes).

Results do not depend on the executor or on the number of workers: they come back in job
order, every job carries its own seeds (each run builds its generators from them), and no
job draws from a generator another job shares. tests/test_campaigns.py holds the pool and a
two-worker ``LocalCluster`` equal to the run in process, row for row.

What travels
    local pool   the workers are forked after the models were checked here; each worker loads
                 the models once (its initializer), from ``models_dir`` (default: the shipped
                 models); jobs and results are pickled through the pool's pipes.
    Dask         each task ships the function *by reference* (module and name) and its job;
                 the code itself must be installed on every worker, at the same version
                 (checked). The models travel once per worker, not per task, as the *bytes*
                 of their files (about 2 MB, gzipped ONNX plus manifests) inside a worker
                 plugin (:mod:`~aftc_companion.research.dask_executor`): a worker on another machine need not
                 have the client's directory, and a worker that joins later gets them too.
                 The plugin writes them to a temporary directory of the worker, and each
                 worker thread loads its own copy on first use (a forest runtime keeps
                 scratch buffers, so two threads must not share one); every file is checked
                 against its manifest there, as here.
"""

from __future__ import annotations

import functools
import importlib.util
import multiprocessing as mp
from collections.abc import Callable, Iterable
from pathlib import Path

from aftc_companion.core.diagnosis import Method
from aftc_companion.io.models import default_models_dir, model_names
from aftc_companion.research.workers import _WORKER, CampaignError, load_into_process, worker_models

__all__ = ["CampaignError", "executor_label", "model_files", "run_jobs", "worker_models"]


def _indexed(fn: Callable, item: tuple[int, object]) -> tuple[int, object]:
    i, job = item
    return i, fn(job)


def run_jobs(fn: Callable, jobs: Iterable, workers: int, models_dir=None, *, scheduler: str | None = None, on_result: Callable[[object], None] | None = None, models: bool = True) -> list:
    """``[fn(job) for job in jobs]``, in job order, on one of three executors.

    - ``scheduler`` given: on the Dask cluster at that address (``workers`` is then the
      cluster's business and ignored); the models travel in a
      :class:`~aftc_companion.research.dask_executor.ModelFilesPlugin`.
    - ``workers`` > 1: on that many forked processes, each with the models loaded once
      (``models`` False: spawned processes, which load nothing).
    - else in this process.

    The models are loaded in this process first, so that a bad model raises here, once
    (:class:`~aftc_companion.core.forest.ModelArtifactError`). ``on_result`` is called here
    with each result as it arrives (in completion order; for a progress bar). ``models``
    False: jobs that need no model (training data, the hyperparameter search): nothing is
    loaded, and a Dask cluster gets no model files (its plugin still checks the version).
    """
    jobs = list(jobs)
    # load once here first: a corrupt or missing model fails once, with its own error, instead
    # of killing every worker the pool would then respawn, forever
    if models:
        load_into_process(models_dir)
    if scheduler is not None:
        _WORKER.clear()
        return _run_dask(fn, jobs, scheduler, model_files(models_dir) if models else {}, on_result)
    if workers <= 1:
        out = []
        for j in jobs:
            out.append(fn(j))
            if on_result is not None:
                on_result(out[-1])
        return out
    _WORKER.clear()
    results: list = [None] * len(jobs)
    if models:  # forked after the models were checked here: each worker loads them once
        ctx, init = mp.get_context("fork"), {"initializer": load_into_process, "initargs": (models_dir,)}
    else:
        # nothing to inherit: fresh interpreters, safe whatever ran here before (a worker forked
        # after the simulator's parallel kernel ran here dies at its first batch: "fork() called
        # from a process already using GNU OpenMP", and the pool then waits forever)
        ctx, init = mp.get_context("spawn"), {}
    with ctx.Pool(workers, **init) as pool:
        for i, r in pool.imap_unordered(functools.partial(_indexed, fn), enumerate(jobs)):
            results[i] = r
            if on_result is not None:
                on_result(r)
    return results


def executor_label(workers: int, scheduler: str | None = None) -> str:
    """Where :func:`run_jobs` runs, in words (for a suite's last line)."""
    if scheduler is not None:
        return f"the Dask cluster at {scheduler}"
    return "1 process" if workers <= 1 else f"{workers} workers"


# --- Dask ---------------------------------------------------------------------------------


def model_files(models_dir=None) -> dict[str, bytes]:
    """The bytes of every model file the methods load, by file name (what a plugin ships)."""
    directory = default_models_dir() if models_dir is None else Path(models_dir)
    files = {}
    for method in Method:
        for name in model_names(method).values():
            for suffix in (".onnx", ".onnx.gz", ".manifest.json"):
                path = directory / f"{name}{suffix}"
                if path.is_file():
                    files[path.name] = path.read_bytes()
    return files


def _run_dask(fn: Callable, jobs: list, scheduler: str, files: dict[str, bytes], on_result) -> list:
    if importlib.util.find_spec("distributed") is None:
        raise CampaignError("--scheduler needs dask.distributed: pip install 'aftc-companion[distributed]'")
    from aftc_companion.research.dask_executor import run_on_cluster

    return run_on_cluster(fn, jobs, scheduler, files, on_result)
