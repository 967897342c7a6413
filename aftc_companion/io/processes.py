"""Child processes and the summary files they report through.

:class:`ChildProcess` runs one Python child and collects its output lines on threads;
:func:`start_pair` starts the companion daemon (``python -m aftc_companion.apps.daemon``)
and the simulated vehicle (``python -m sitl_shim.mavlink``) over UDP, as ``aftc demo`` and
``aftc bench daemon`` do. The two modules are started by name, never imported here.

Processes report to each other through a summary JSON file written at exit, never through
their text output: :func:`write_json_atomic` writes one (a reader never sees half a file),
:func:`output_path_problem` lets a writer refuse a path it could not write before it starts
its work, and :func:`read_summary` reads one back with a one-line error. The vehicle's file
is described in ``docs/mavlink.md``, the daemon's in ``docs/daemon.md``;
:func:`sitl_summary_line` is the vehicle's human line, rendered from its ``stats``.

:func:`start_pair` can run the daemon under a CPU quota (``daemon_cpu_quota``, a
:class:`~aftc_companion.io.cpu_quota.CpuQuota`): the slow companion computer of
``aftc bench daemon --cpu-quota``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from aftc_companion.io.cpu_quota import CpuQuota

__all__ = [
    "ChildProcess",
    "ProcessPair",
    "start_pair",
    "write_json_atomic",
    "output_path_problem",
    "read_summary",
    "sitl_summary_line",
    "DAEMON_MODULE",
    "VEHICLE_MODULE",
    "LOCALHOST",
    "READY_TIMEOUT_S",
    "EXIT_TIMEOUT_S",
    "numba_without_scipy_blas",
]

DAEMON_MODULE = "aftc_companion.apps.daemon"
VEHICLE_MODULE = "sitl_shim.mavlink"
LOCALHOST = "127.0.0.1"
READY_TIMEOUT_S = 60.0  # the daemon loads its forests (a few seconds on a small machine)
EXIT_TIMEOUT_S = 10.0


class ChildProcess:
    """A child Python process whose stdout and stderr lines are collected on threads.

    A waiter thread reaps the child with ``os.wait4`` (so its CPU use is known
    exactly) and signals an event; every wait here is on that event or on a
    condition, never a poll. :meth:`close` always reaps the process (SIGTERM,
    then SIGKILL after a timeout).
    """

    def __init__(self, name: str, argv: Sequence[str], *, echo: bool = False, cwd: str | Path | None = None) -> None:
        self.name = name
        self.lines: list[str] = []  # stderr (the logs)
        self.stdout_lines: list[str] = []
        self.echo = echo
        self.rusage = None
        self.returncode: int | None = None
        self._cond = threading.Condition()
        self._exited = threading.Event()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, *argv], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd,
        )
        self._threads = [
            threading.Thread(target=self._read, args=(self.proc.stderr, self.lines), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stdout, self.stdout_lines), daemon=True),
            threading.Thread(target=self._reap, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _read(self, stream, sink: list[str]) -> None:
        for line in stream:
            line = line.rstrip("\n")
            with self._cond:
                sink.append(line)
                self._cond.notify_all()
            if self.echo:
                print(f"{self.name:>9} | {line}", file=sys.stderr, flush=True)
        stream.close()

    def _reap(self) -> None:
        _, status, usage = os.wait4(self.proc.pid, 0)
        with self._cond:
            self.rusage = usage
            self.returncode = self.proc.returncode = os.waitstatus_to_exitcode(status)
            self._exited.set()
            self._cond.notify_all()

    @property
    def running(self) -> bool:
        return not self._exited.is_set()

    def wait_for_line(self, text: str, timeout_s: float) -> str | None:
        """The first stderr line containing ``text``; None when the timeout passes or the process ends first."""

        def found():
            return next((l for l in self.lines if text in l), None)

        with self._cond:
            self._cond.wait_for(lambda: found() is not None or self._exited.is_set(), timeout_s)
            return found()

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to end by itself; TimeoutError if it does not (it keeps running)."""
        if not self._exited.wait(timeout_s):
            raise TimeoutError(f"{self.name} did not exit within {timeout_s:g} s")
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, sig: int) -> None:
        with self._cond:
            if not self._exited.is_set():
                os.kill(self.proc.pid, sig)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = EXIT_TIMEOUT_S) -> int:
        """Signal the process and wait for it (SIGKILL after ``timeout_s``)."""
        self.send_signal(sig)
        if not self._exited.wait(timeout_s):
            self.send_signal(signal.SIGKILL)
            self._exited.wait()
        return self.returncode  # type: ignore[return-value]

    def close(self) -> None:
        """Reap the process whatever state it is in, and join the reader threads."""
        self.stop()
        for t in self._threads:
            t.join(EXIT_TIMEOUT_S)

    @property
    def cpu_s(self) -> float:
        """User + system CPU seconds of the reaped process (NaN before)."""
        return math.nan if self.rusage is None else self.rusage.ru_utime + self.rusage.ru_stime


@dataclass
class ProcessPair:
    """The daemon and the vehicle processes of one run, and the files they write."""

    daemon: ChildProcess
    vehicle: ChildProcess | None
    workdir: Path
    daemon_summary_path: Path  # {detections: [...], stats: {...}} (docs/daemon.md)
    vehicle_summary_path: Path  # {stats, faults, metrics} (docs/mavlink.md)
    trace_path: Path | None
    daemon_quota: CpuQuota | None = None  # the daemon's CPU quota (start_pair's daemon_cpu_quota); its counters stay readable after close()

    def close(self) -> None:
        """Reap both processes, then remove the daemon's quota cgroup (if any)."""
        try:
            for child in (self.vehicle, self.daemon):
                if child is not None:
                    child.close()
        finally:
            if self.daemon_quota is not None:
                self.daemon_quota.close()


def start_pair(
    workdir: Path,
    *,
    vehicle_args: Sequence[str],
    daemon_args: Sequence[str] = (),
    onboard_port: int = 14540,
    onboard_local_port: int = 14580,
    gcs_port: int = 14550,
    gcs_local_port: int = 18570,
    trace: bool = True,
    wait_ready: bool = True,
    echo: bool = False,
    daemon_cpu_quota: CpuQuota | float | None = None,
) -> ProcessPair:
    """Start the daemon, wait until it is ready (``wait_ready``), then the vehicle.

    The daemon listens on ``udpin://127.0.0.1:onboard_port``; the vehicle's
    onboard link sends there from ``onboard_local_port``, its GCS link to
    ``gcs_port`` from ``gcs_local_port``. Both write their summary JSON into
    ``workdir`` (``summary.json``, ``vehicle_summary.json``), the vehicle its
    trace too (``trace.npz``, with ``trace``). On any failure both are reaped.

    ``daemon_cpu_quota`` (a :class:`~aftc_companion.io.cpu_quota.CpuQuota`, or a share of one
    core to make one with its default period) runs the daemon as a slow computer: it goes under
    the quota right after it is spawned, so it loads its models throttled too; the vehicle runs
    free (the wait for the daemon's ready line is ``READY_TIMEOUT_S / share``). The quota is
    opened here if it is not yet (``QuotaUnavailable`` before anything starts where no quota
    can be set), kept as ``ProcessPair.daemon_quota`` and closed by :meth:`ProcessPair.close`
    (its counters stay readable). Without it, nothing changes.
    """
    daemon_summary = workdir / "summary.json"
    vehicle_summary = workdir / "vehicle_summary.json"
    trace_path = workdir / "trace.npz" if trace else None
    quota = None if daemon_cpu_quota is None else daemon_cpu_quota if isinstance(daemon_cpu_quota, CpuQuota) else CpuQuota(daemon_cpu_quota)
    if quota is not None:
        quota.open()
    try:
        daemon = ChildProcess(
            "companion",
            ["-m", DAEMON_MODULE, "--connection", f"udpin://{LOCALHOST}:{onboard_port}", "--summary-json", str(daemon_summary), *daemon_args],
            echo=echo,
        )
    except BaseException:
        if quota is not None:
            quota.close()
        raise
    pair = ProcessPair(daemon, None, workdir, daemon_summary, vehicle_summary, trace_path, quota)
    try:
        if quota is not None:
            quota.add(daemon.proc.pid)
        ready_timeout_s = READY_TIMEOUT_S / (quota.share if quota is not None else 1.0)  # a throttled daemon loads that much slower
        if wait_ready and daemon.wait_for_line("companion ready", ready_timeout_s) is None:
            raise RuntimeError(f"the daemon did not get ready: {' / '.join(daemon.lines[-5:]) or 'no output'}")
        argv = [
            "-m", VEHICLE_MODULE,
            "--host", LOCALHOST,
            "--onboard-port", str(onboard_port), "--onboard-local-port", str(onboard_local_port),
            "--gcs-port", str(gcs_port), "--gcs-local-port", str(gcs_local_port),
            "--summary-json", str(vehicle_summary),
            *vehicle_args,
        ]
        if trace_path is not None:
            argv += ["--trace", str(trace_path)]
        pair.vehicle = ChildProcess("vehicle", argv, echo=echo)
    except BaseException:
        pair.close()
        raise
    return pair


# --- the summary files -------------------------------------------------------------------

def output_path_problem(path: str | Path) -> str | None:
    """Why a file could not be written at ``path`` (its folder missing or not writable, or it is a folder); None when it could."""
    path = Path(path)
    parent = path.parent
    if path.is_dir():
        return f"{path} is a directory"
    if not parent.is_dir():
        return f"no such directory: {parent}"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"directory not writable: {parent}"
    return None


def write_json_atomic(path: str | Path, doc: Mapping) -> None:
    """Write ``doc`` as JSON to ``path`` through a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # same folder: os.replace is atomic there
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2, allow_nan=False)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_summary(path: str | Path, who: str) -> dict:
    """The JSON object a child wrote at ``path``; RuntimeError with one line naming ``who`` when it is missing or not an object."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RuntimeError(f"the {who} wrote no summary ({path})") from None
    except (OSError, ValueError) as exc:
        raise RuntimeError(f"cannot read the {who}'s summary {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise RuntimeError(f"the {who}'s summary {path} is not a JSON object")
    return doc


def sitl_summary_line(stats: Mapping) -> str:
    """The vehicle's human summary line (``sitl: N steps ...``) from the ``stats`` of its summary JSON."""
    rtf, cpu = (math.nan if stats[k] is None else stats[k] for k in ("real_time_factor", "cpu_fraction"))
    return (
        f"sitl: {stats['steps']} steps ({stats['sim_time_s']:.3f} s simulated) in {stats['wall_time_s']:.3f} s, "
        f"real-time factor {rtf:.2f}, cpu {100 * cpu:.0f} %, "
        f"corrections used {stats['corrections_used']} (flown {stats['steps_on_correction']}, rejected {stats['corrections_rejected']}, "
        f"stale {stats['corrections_stale']}, refused: foreign {stats.get('corrections_foreign', 0)}, unknown sample {stats.get('corrections_unknown', 0)}, "
        f"implausible {stats.get('corrections_implausible', 0)}), lockstep timeouts {stats['lockstep_timeouts']}, overruns {stats['overruns']}, "
        f"faults injected {stats['faults_injected']}, bad frames {stats['bad_frames']}"
    )


def memory_mb(pid: int | None = None) -> dict[str, float]:
    """The memory in MB of this process (or of process ``pid``): ``rss`` (resident now),
    ``anon`` (its private part, the rest being pages of shared libraries and files), ``peak``
    (highest resident so far). NaN where the OS does not tell (``/proc`` is Linux), or once
    process ``pid`` is gone.

    ``peak`` is the kernel's high-water mark of the process's own address space (``VmHWM``),
    not ``ru_maxrss``: a child started by ``subprocess`` (vfork, then exec) inherits in
    ``ru_maxrss`` its parent's high-water mark at the exec, so a small daemon started by a big
    bench would report the bench's peak. Where ``/proc`` is missing, ``ru_maxrss`` it is."""
    import resource

    fields = {"VmRSS:": "rss", "RssAnon:": "anon", "VmHWM:": "peak"}
    out = {"rss": math.nan, "anon": math.nan, "peak": math.nan}
    with contextlib.suppress(OSError, ValueError, IndexError):
        with open(f"/proc/{'self' if pid is None else pid}/status", encoding="ascii") as fh:
            for line in fh:
                key = fields.get(line.split(None, 1)[0] if line.strip() else "")
                if key is not None:
                    out[key] = int(line.split()[1]) / 1024
    if pid is None and math.isnan(out["peak"]):
        out["peak"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def release_freed_memory() -> None:
    """Give the heap's freed pages back to the OS (glibc ``malloc_trim``; elsewhere nothing).

    Loading a forest into onnxruntime allocates about twice what the session keeps; without
    this the difference stays resident for the life of the process."""
    import ctypes
    import ctypes.util

    with contextlib.suppress(OSError, AttributeError, TypeError):
        name = ctypes.util.find_library("c")
        if name is not None:
            ctypes.CDLL(name).malloc_trim(0)


class _RefuseImports:
    """A ``sys.meta_path`` finder that makes importing the given packages fail."""

    def __init__(self, packages: Sequence[str]) -> None:
        self._packages = tuple(packages)

    def find_spec(self, name, path=None, target=None):
        if any(name == p or name.startswith(p + ".") for p in self._packages):
            raise ImportError(f"{name} is kept out of this process", name=name)
        return None


@contextlib.contextmanager
def numba_without_scipy_blas():
    """Within it, numba's first compilation (or cache load) finds no scipy BLAS: numba then
    leaves ``scipy.linalg`` unimported (13 MB resident, its OpenBLAS and LAPACK wrappers)
    instead of importing it to check that ``np.dot`` could be compiled. No kernel of this
    project calls BLAS (a kernel that did would fail to compile here, at the warm-up).

    Nothing is changed when numba's array maths or ``scipy.linalg`` are already loaded (a
    test process); after the block ``scipy.linalg`` imports normally. Yields whether the
    block took effect."""
    if "numba.np.arraymath" in sys.modules or "scipy.linalg" in sys.modules:
        yield False
        return
    finder = _RefuseImports(("scipy.linalg",))
    sys.meta_path.insert(0, finder)
    try:
        yield True
    finally:
        sys.meta_path.remove(finder)
