"""A slow companion computer one can reproduce: a process under a CPU quota (Linux cgroups).

:class:`CpuQuota` creates a fresh cgroup with a CPU bandwidth limit, puts processes in it by
pid and removes it again::

    with CpuQuota(0.25) as quota:          # a quarter of one core: 2.5 ms of CPU per 10 ms
        child = subprocess.Popen([...])
        quota.add(child.pid)
        ...
        print(quota.counters())            # periods, throttled periods, throttled time

The kernel's CFS bandwidth control gives the group ``quota`` microseconds of CPU in every
``period`` (cgroup v2: ``cpu.max`` = ``"QUOTA PERIOD"``; v1: ``cpu.cfs_quota_us`` and
``cpu.cfs_period_us``). A group that has spent its quota is *throttled*: none of its threads
runs until the next period begins. So a share is not a slower CPU but a CPU that stops: with
a share of 0.10 at a 10 ms period the process may run 1 ms and then wait 9 ms. For a daemon
that answers each sample as it comes, an answer can be that much later than on the free
machine; the round trip grows by up to ``period * (1 - share)`` (:attr:`CpuQuota.worst_stall_ms`),
while the daemon keeps up as long as its mean CPU per sample fits in the share.

The kernel's least quota is 1 ms and its period lies in 1 ms .. 1 s. By default the period is
10 ms (lengthened to ``1 ms / share`` for shares below 0.1, so that the quota is the kernel's
least): short, so that a stall is short. Both can be chosen (``period_ms``) and are validated
with a :class:`ValueError` saying what is allowed.

Where it goes: a cgroup v2 hierarchy whose ``cpu`` controller can be enabled for a new child
(``cpu.max``) is preferred; else the cgroup v1 ``cpu`` controller (``cpu.cfs_*``). The new
cgroup is a child of this process's own cgroup in that hierarchy (or of the hierarchy's root),
named ``aftc-quota-<pid>-<random>``. Closing it moves any process still in it back to that
parent and removes the directory; a cgroup left behind by a process that was killed before it
could close (its pid in the name no longer alive, no process in it) is removed by the next
:class:`CpuQuota` opened beside it.

:func:`quota_unavailable_reason` says in one line why no quota can be set on this machine (not
root, no cpu controller, a read-only cgroup file system in a container), or None: it tries,
creating, limiting and removing a probe cgroup. Callers skip with that line.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "CpuQuota",
    "QuotaCounters",
    "QuotaUnavailable",
    "quota_unavailable_reason",
    "default_period_ms",
    "KERNEL_MIN_QUOTA_MS",
    "KERNEL_MAX_PERIOD_MS",
    "DEFAULT_PERIOD_MS",
]

KERNEL_MIN_QUOTA_MS = 1.0  # the kernel refuses a smaller cfs quota (EINVAL)
KERNEL_MIN_PERIOD_MS = 1.0
KERNEL_MAX_PERIOD_MS = 1000.0
DEFAULT_PERIOD_MS = 10.0  # a throttled process stalls at most period * (1 - share)
NAME_PREFIX = "aftc-quota-"
_NAME = re.compile(re.escape(NAME_PREFIX) + r"(\d+)-[0-9a-f]+$")
_REMOVE_TIMEOUT_S = 2.0  # an exiting process can hold its cgroup busy for a moment


class QuotaUnavailable(RuntimeError):
    """No CPU quota can be set here; the message is the one-line reason."""


@dataclass(frozen=True)
class QuotaCounters:
    """The cgroup's bandwidth counters since it was created (``cpu.stat``).

    ``nr_periods``: periods in which a process of the group wanted to run; ``nr_throttled``:
    those in which it spent the quota and was stopped until the period's end;
    ``throttled_s``: the stopped time summed over them and over the CPUs the group's threads
    waited on (seconds of wall time; with two busy threads it can exceed the wall time);
    ``usage_s``: CPU seconds the group used (None where the hierarchy does not count it:
    cgroup v1 without ``cpuacct`` mounted beside ``cpu``).
    """

    nr_periods: int
    nr_throttled: int
    throttled_s: float
    usage_s: float | None

    def __sub__(self, other: QuotaCounters) -> QuotaCounters:
        """The counts between two readings (``later - earlier``)."""
        usage = None if self.usage_s is None or other.usage_s is None else self.usage_s - other.usage_s
        return QuotaCounters(self.nr_periods - other.nr_periods, self.nr_throttled - other.nr_throttled, self.throttled_s - other.throttled_s, usage)

    @property
    def throttled_fraction(self) -> float:
        """The share of the active periods that were throttled (NaN without a period)."""
        return self.nr_throttled / self.nr_periods if self.nr_periods else math.nan

    def as_dict(self) -> dict:
        return {"nr_periods": self.nr_periods, "nr_throttled": self.nr_throttled, "throttled_s": self.throttled_s, "usage_s": self.usage_s}


def default_period_ms(share: float) -> float:
    """The period for ``share``: 10 ms, or longer where the quota would fall below the kernel's 1 ms."""
    return max(DEFAULT_PERIOD_MS, KERNEL_MIN_QUOTA_MS / share)


def _validate(share: float, period_ms: float | None) -> tuple[int, int]:
    """(quota_us, period_us) for ``share`` of one core at ``period_ms``; ValueError naming what is wrong."""
    if isinstance(share, bool) or not isinstance(share, (int, float)) or not math.isfinite(share) or not 0.0 < share <= 1.0:
        raise ValueError(f"CPU quota share must be a number in (0, 1] (of one core), got {share!r}")
    if period_ms is None:
        if share * KERNEL_MAX_PERIOD_MS < KERNEL_MIN_QUOTA_MS:
            raise ValueError(f"CPU quota share must be at least {KERNEL_MIN_QUOTA_MS / KERNEL_MAX_PERIOD_MS:g} (the kernel's least quota in its longest period), got {share:g}")
        period_ms = default_period_ms(share)
    if isinstance(period_ms, bool) or not isinstance(period_ms, (int, float)) or not math.isfinite(period_ms):
        raise ValueError(f"CPU quota period must be a number of ms, got {period_ms!r}")
    if not KERNEL_MIN_PERIOD_MS <= period_ms <= KERNEL_MAX_PERIOD_MS:
        raise ValueError(f"CPU quota period must lie in {KERNEL_MIN_PERIOD_MS:g}..{KERNEL_MAX_PERIOD_MS:g} ms (the kernel's bounds), got {period_ms:g} ms")
    period_us = round(period_ms * 1000)
    quota_us = round(share * period_us)
    if quota_us < KERNEL_MIN_QUOTA_MS * 1000:
        raise ValueError(
            f"a share of {share:g} at a {period_ms:g} ms period is {quota_us / 1000:g} ms of CPU, below the kernel's least quota of "
            f"{KERNEL_MIN_QUOTA_MS:g} ms; use a period of at least {KERNEL_MIN_QUOTA_MS / share:g} ms"
        )
    return quota_us, period_us


# --- finding a hierarchy ------------------------------------------------------------------


@dataclass(frozen=True)
class _Hierarchy:
    version: int  # 1 or 2
    parent: Path  # the directory the new cgroup is made in


def _mounts() -> list[tuple[str, Path, str, set[str]]]:
    """(file system type, mount point, root within the hierarchy, super options) of every cgroup mount."""
    out = []
    with contextlib.suppress(OSError):
        with open("/proc/self/mountinfo", encoding="utf-8") as fh:
            for line in fh:
                left, _, right = line.partition(" - ")
                fields, tail = left.split(), right.split()
                if len(fields) >= 5 and len(tail) >= 3 and tail[0] in ("cgroup", "cgroup2"):
                    out.append((tail[0], Path(fields[4].replace("\\040", " ")), fields[3], set(tail[2].split(","))))
    return out


def _own_cgroups() -> dict[str, str]:
    """This process's cgroup path by hierarchy: ``"0"`` for v2, each v1 controller by name."""
    out = {}
    with contextlib.suppress(OSError):
        with open("/proc/self/cgroup", encoding="utf-8") as fh:
            for line in fh:
                num, controllers, path = line.rstrip("\n").split(":", 2)
                if num == "0" and not controllers:
                    out["0"] = path
                for c in controllers.split(","):
                    if c:
                        out[c] = path
    return out


def _candidates(mount: Path, mount_root: str, own: str | None) -> list[Path]:
    """Where a new cgroup could go: under this process's own cgroup, else at the mount's top."""
    out = []
    if own is not None:
        rel = own
        if mount_root != "/" and (own == mount_root or own.startswith(mount_root + "/")):
            rel = own[len(mount_root):]
        path = mount / rel.lstrip("/")
        if path.is_dir():
            out.append(path)
    if mount not in out:
        out.append(mount)
    return out


def _v2_parent_ready(parent: Path) -> str | None:
    """Why children of ``parent`` cannot get the cpu controller (v2), or None after enabling it."""
    try:
        controllers = (parent / "cgroup.controllers").read_text().split()
    except OSError as exc:
        return f"cannot read {parent / 'cgroup.controllers'}: {exc.strerror}"
    if "cpu" not in controllers:
        return f"cgroup v2 at {parent} has no cpu controller"
    try:
        if "cpu" not in (parent / "cgroup.subtree_control").read_text().split():
            (parent / "cgroup.subtree_control").write_text("+cpu")
    except OSError as exc:
        return f"cannot enable the cpu controller in {parent / 'cgroup.subtree_control'}: {exc.strerror}"
    return None


def _hierarchies() -> tuple[list[_Hierarchy], list[str]]:
    """The places a quota could be set, best first (v2 before v1), and why others were passed over."""
    own = _own_cgroups()
    found: list[_Hierarchy] = []
    why: list[str] = []
    mounts = _mounts()
    for fstype, point, root, options in mounts:
        if fstype == "cgroup2":
            for parent in _candidates(point, root, own.get("0")):
                reason = _v2_parent_ready(parent)
                if reason is None:
                    found.append(_Hierarchy(2, parent))
                    break
                why.append(reason)
    for fstype, point, root, options in mounts:
        if fstype == "cgroup" and "cpu" in options:
            found.extend(_Hierarchy(1, parent) for parent in _candidates(point, root, own.get("cpu")))
    if not any(fstype == "cgroup" and "cpu" in options for fstype, _, _, options in mounts):
        why.append("no cgroup v1 cpu controller mounted")
    if not mounts:
        why = ["no cgroup file system mounted (none in /proc/self/mountinfo)"]
    return found, why


# --- one cgroup ---------------------------------------------------------------------------


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _procs(path: Path) -> list[int]:
    with contextlib.suppress(OSError):
        return [int(p) for p in (path / "cgroup.procs").read_text().split()]
    return []


def _remove(path: Path, parent: Path) -> None:
    """Move every process in ``path`` back to ``parent`` and remove the directory (retrying while
    an exiting process keeps it busy, up to a few seconds); OSError if it stays."""
    deadline = time.monotonic() + _REMOVE_TIMEOUT_S
    while True:
        for pid in _procs(path):
            with contextlib.suppress(ProcessLookupError, FileNotFoundError):
                (parent / "cgroup.procs").write_text(str(pid))
        try:
            path.rmdir()
            return
        except FileNotFoundError:
            return
        except OSError as exc:
            if exc.errno != errno.EBUSY or time.monotonic() > deadline:
                raise
        time.sleep(0.01)  # a process leaving the group: the kernel lets go of it within a tick or two


def _sweep_stale(parent: Path) -> None:
    """Remove empty ``aftc-quota-*`` cgroups in ``parent`` whose creator is no longer alive."""
    with contextlib.suppress(OSError):
        for child in parent.iterdir():
            m = _NAME.match(child.name)
            if m and child.is_dir() and not _pid_alive(int(m.group(1))) and not _procs(child):
                with contextlib.suppress(OSError):
                    child.rmdir()


def _read_stat(path: Path, version: int) -> QuotaCounters:
    stat = {}
    for line in (path / "cpu.stat").read_text().splitlines():
        key, _, value = line.partition(" ")
        with contextlib.suppress(ValueError):
            stat[key] = int(value)
    if version == 2:
        return QuotaCounters(stat.get("nr_periods", 0), stat.get("nr_throttled", 0), stat.get("throttled_usec", 0) * 1e-6, stat["usage_usec"] * 1e-6 if "usage_usec" in stat else None)
    usage = None
    with contextlib.suppress(OSError, ValueError):
        usage = int((path / "cpuacct.usage").read_text()) * 1e-9  # cpu and cpuacct mounted together
    return QuotaCounters(stat.get("nr_periods", 0), stat.get("nr_throttled", 0), stat.get("throttled_time", 0) * 1e-9, usage)


class CpuQuota:
    """A fresh cgroup that lets its processes use ``share`` of one core (see the module docstring).

    ``share`` in (0, 1]; ``period_ms`` the bandwidth period (default :func:`default_period_ms`:
    10 ms, longer for shares below 0.1), within the kernel's 1 ms .. 1 s, with a quota
    (``share * period_ms``) of at least 1 ms. Both are checked here (:class:`ValueError`); the
    cgroup is made by :meth:`open` (or entering the ``with`` block), which raises
    :class:`QuotaUnavailable` with a one-line reason where no quota can be set.
    :meth:`close` (or leaving the block, also on an error) moves any process still inside back
    to the parent and removes the cgroup; the counters read then stay readable.
    """

    def __init__(self, share: float, period_ms: float | None = None) -> None:
        self.quota_us, self.period_us = _validate(share, period_ms)
        self.share = float(share)
        self.path: Path | None = None  # the cgroup's directory while open
        self.version: int | None = None  # 1 or 2 once opened
        self._parent: Path | None = None
        self._final: QuotaCounters | None = None

    @property
    def period_ms(self) -> float:
        return self.period_us / 1000

    @property
    def quota_ms(self) -> float:
        """CPU time the group may use in one period."""
        return self.quota_us / 1000

    @property
    def worst_stall_ms(self) -> float:
        """The longest a throttled process waits for its next period: ``period - quota``."""
        return (self.period_us - self.quota_us) / 1000

    @property
    def is_open(self) -> bool:
        return self.path is not None

    def describe(self) -> str:
        """``25 % of one core (2.5 ms of CPU per 10 ms period, cgroup v1)``."""
        where = f", cgroup v{self.version}" if self.version is not None else ""
        return f"{100 * self.share:g} % of one core ({self.quota_ms:g} ms of CPU per {self.period_ms:g} ms period{where})"

    def as_dict(self) -> dict:
        """Share, period, quota and worst stall (ms), the cgroup version."""
        return {"share": self.share, "period_ms": self.period_ms, "quota_ms": self.quota_ms, "worst_stall_ms": self.worst_stall_ms, "cgroup_version": self.version}

    def open(self) -> CpuQuota:
        """Create the cgroup and set its bandwidth; QuotaUnavailable (one line) where it cannot."""
        if self.path is not None:
            return self
        found, why = _hierarchies()
        for h in found:
            path = h.parent / f"{NAME_PREFIX}{os.getpid()}-{os.urandom(4).hex()}"
            try:
                path.mkdir()
            except OSError as exc:
                why.append(f"cannot create a cgroup in {h.parent} (cgroup v{h.version}): {exc.strerror}{'' if os.geteuid() == 0 else ' (not root)'}")
                continue
            try:
                if h.version == 2:
                    (path / "cpu.max").write_text(f"{self.quota_us} {self.period_us}")
                else:
                    (path / "cpu.cfs_period_us").write_text(str(self.period_us))
                    (path / "cpu.cfs_quota_us").write_text(str(self.quota_us))
                _read_stat(path, h.version)
            except (OSError, KeyError) as exc:
                with contextlib.suppress(OSError):
                    _remove(path, h.parent)
                why.append(f"cannot set a CPU quota in {path.parent} (cgroup v{h.version}): {getattr(exc, 'strerror', None) or exc}")
                continue
            self.path, self.version, self._parent, self._final = path, h.version, h.parent, None
            _sweep_stale(h.parent)
            return self
        raise QuotaUnavailable("no CPU quota here: " + ("; ".join(dict.fromkeys(why)) or "no cgroup hierarchy with a cpu controller"))

    def add(self, pid: int) -> None:
        """Put process ``pid`` (all its threads, and the children it starts afterwards) under the quota."""
        if self.path is None:
            raise RuntimeError("the CPU quota is not open (use it as a context manager or call open())")
        (self.path / "cgroup.procs").write_text(str(int(pid)))

    def pids(self) -> list[int]:
        """The processes in the group now (empty once closed)."""
        return [] if self.path is None else _procs(self.path)

    def counters(self) -> QuotaCounters:
        """The group's counters now; after :meth:`close`, those read as it closed."""
        if self.path is None:
            if self._final is None:
                raise RuntimeError("the CPU quota was never opened")
            return self._final
        return _read_stat(self.path, self.version)  # type: ignore[arg-type]

    def close(self) -> None:
        """Read the counters a last time, move any process left back to the parent, remove the cgroup."""
        if self.path is None:
            return
        path, parent = self.path, self._parent
        with contextlib.suppress(OSError, KeyError):
            self._final = _read_stat(path, self.version)  # type: ignore[arg-type]
        self.path = None
        _remove(path, parent)  # type: ignore[arg-type]

    def __enter__(self) -> CpuQuota:
        return self.open()

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"CpuQuota(share={self.share:g}, period_ms={self.period_ms:g}{', open at ' + str(self.path) if self.path else ''})"


def quota_unavailable_reason() -> str | None:
    """Why no CPU quota can be set on this machine (one line), or None when it can.

    It tries: a probe cgroup is created with the kernel's least quota and removed again."""
    try:
        with CpuQuota(KERNEL_MIN_QUOTA_MS / DEFAULT_PERIOD_MS):
            pass
    except QuotaUnavailable as exc:
        return str(exc)
    except OSError as exc:
        return f"no CPU quota here: {exc}"
    return None
