"""The Dask side of :func:`aftc_companion.research.jobs.run_jobs` (the ``distributed`` extra).

Imported only when a campaign is given a scheduler address. :class:`ModelFilesPlugin` carries
the model files' bytes to every worker once (docs/campaigns.md, "What travels");
:func:`run_on_cluster` maps the jobs and gathers the results in job order.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from distributed import Client, as_completed
from distributed.diagnostics.plugin import WorkerPlugin

from aftc_companion import __version__
from aftc_companion.research.workers import CampaignError, set_plugin_dir

__all__ = ["CONNECT_TIMEOUT_S", "ModelFilesPlugin", "run_on_cluster"]

#: how long the client tries to reach the scheduler before it gives up
CONNECT_TIMEOUT_S = 10


class ModelFilesPlugin(WorkerPlugin):
    """The model files' bytes and the package version, for every worker of a cluster.

    ``setup`` refuses a worker whose aftc-companion is another version (its code would not
    be the client's), writes the files into a temporary directory of the worker and points
    :func:`~aftc_companion.research.jobs.worker_models` there (each worker thread then loads
    its own copy); ``teardown`` removes the directory.
    """

    name = "aftc-models"

    def __init__(self, files: dict[str, bytes], version: str = __version__) -> None:
        self.files = files
        self.version = version
        self._dir: str | None = None

    def setup(self, worker=None) -> None:
        if self.version != __version__:
            raise CampaignError(f"worker has aftc-companion {__version__}, the client {self.version}: install the same version on every worker")
        self._dir = tempfile.mkdtemp(prefix="aftc-models-")
        for name, data in self.files.items():
            (Path(self._dir) / name).write_bytes(data)
        set_plugin_dir(self._dir)

    def teardown(self, worker=None) -> None:
        set_plugin_dir(None)
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


def run_on_cluster(fn: Callable, jobs: list, scheduler: str, files: dict[str, bytes], on_result: Callable[[object], None] | None = None) -> list:
    """``[fn(job) for job in jobs]`` on the cluster at ``scheduler``, in job order."""
    try:
        client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    with client:
        if not client.scheduler_info().get("workers"):
            client.wait_for_workers(1, timeout=30)
        client.register_plugin(ModelFilesPlugin(files), name=ModelFilesPlugin.name)
        futures = client.map(fn, jobs, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list = [None] * len(jobs)
        try:
            for fut in as_completed(futures, loop=client.loop):
                r = fut.result()
                results[index[fut.key]] = r
                if on_result is not None:
                    on_result(r)
        except BaseException:  # a job failed, or Ctrl-C: stop the others
            client.cancel(futures)
            raise
        finally:
            client.unregister_worker_plugin(ModelFilesPlugin.name)
    return results
