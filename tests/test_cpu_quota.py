"""``io.cpu_quota``: a process under a CPU quota uses at most its share, is throttled, and the
cgroup is gone afterwards; bad shares and periods are refused; without a writable cpu
controller everything skips with the harness's own reason."""

from __future__ import annotations

import math

import pytest

from aftc_companion.io import cpu_quota
from aftc_companion.io.cpu_quota import CpuQuota, QuotaCounters, QuotaUnavailable, quota_unavailable_reason
from aftc_companion.io.processes import ChildProcess

SHARE = 0.20  # of one core
SHARE_CEILING = 0.35  # a generous bound on what the busy child may use under SHARE
BUSY_S = 1.5  # the busy child's loop, in wall time
BUSY_LOOP = f"import time\nend = time.monotonic() + {BUSY_S}\nwhile time.monotonic() < end:\n    pass\n"
DEAD_PID = 999_999_999  # above the kernel's pid_max (4 194 304): never a live process
CHILD_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def quota_available() -> None:
    reason = quota_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)


def test_a_busy_child_under_a_fifth_of_a_core_uses_about_that_and_is_throttled(quota_available):
    with CpuQuota(SHARE) as quota:
        path = quota.path
        assert path is not None and path.is_dir() and path.name.startswith(cpu_quota.NAME_PREFIX)
        child = ChildProcess("busy", ["-c", BUSY_LOOP])
        try:
            quota.add(child.proc.pid)
            assert child.proc.pid in quota.pids()
            assert child.wait(CHILD_TIMEOUT_S) == 0
        finally:
            child.close()
        counters = quota.counters()
    # the child's CPU over at least its loop's wall time (its interpreter's start before add() adds a little)
    assert child.cpu_s / BUSY_S < SHARE_CEILING
    assert counters.nr_periods > 0 and counters.nr_throttled > 0 and counters.throttled_s > 0
    assert not path.exists()
    assert quota.counters() == counters  # the last reading stays readable
    assert quota.pids() == []


def test_processes_left_inside_go_back_to_the_parent_and_the_cgroup_is_removed(quota_available):
    idle = ChildProcess("idle", ["-c", "import threading; threading.Event().wait()"])
    try:
        with CpuQuota(0.5) as quota:
            path = quota.path
            quota.add(idle.proc.pid)
            assert quota.pids() == [idle.proc.pid]
        assert not path.exists()
        assert idle.running  # moved back, not killed
    finally:
        idle.close()


def test_the_cgroup_is_removed_on_an_error_inside_the_block(quota_available):
    with pytest.raises(ZeroDivisionError):
        with CpuQuota(0.5) as quota:
            path = quota.path
            1 / 0
    assert not path.exists()


def test_a_cgroup_left_by_a_dead_creator_is_swept_when_the_next_opens(quota_available):
    with CpuQuota(0.5) as quota:
        stale = quota.path.parent / f"{cpu_quota.NAME_PREFIX}{DEAD_PID}-0"
    stale.mkdir()
    try:
        with CpuQuota(0.5):
            assert not stale.exists()
    finally:
        if stale.exists():
            stale.rmdir()


def test_the_quota_is_written_as_asked(quota_available):
    with CpuQuota(0.25, period_ms=20.0) as quota:
        if quota.version == 2:
            assert (quota.path / "cpu.max").read_text().split() == ["5000", "20000"]
        else:
            assert (quota.path / "cpu.cfs_quota_us").read_text().strip() == "5000"
            assert (quota.path / "cpu.cfs_period_us").read_text().strip() == "20000"
        assert quota.as_dict() == {"share": 0.25, "period_ms": 20.0, "quota_ms": 5.0, "worst_stall_ms": 15.0, "cgroup_version": quota.version}


@pytest.mark.parametrize(
    ("share", "period_ms", "needle"),
    [
        (0.0, None, "in (0, 1]"),
        (-0.1, None, "in (0, 1]"),
        (1.5, None, "in (0, 1]"),
        (math.nan, None, "in (0, 1]"),
        ("0.5", None, "in (0, 1]"),
        (0.0005, None, "at least 0.001"),
        (0.05, 10.0, "use a period of at least 20 ms"),
        (0.5, 0.5, "1..1000 ms"),
        (0.5, 2000.0, "1..1000 ms"),
        (0.5, math.inf, "a number of ms"),
    ],
)
def test_bad_shares_and_periods_are_refused(share, period_ms, needle):
    with pytest.raises(ValueError) as err:
        CpuQuota(share, period_ms)
    assert needle in str(err.value)


def test_the_default_period_is_short_and_keeps_the_kernels_least_quota():
    assert CpuQuota(0.25).period_ms == 10.0 and CpuQuota(0.25).quota_ms == 2.5 and CpuQuota(0.25).worst_stall_ms == 7.5
    assert CpuQuota(0.10).quota_ms == 1.0
    assert CpuQuota(0.05).period_ms == 20.0 and CpuQuota(0.05).quota_ms == 1.0
    assert CpuQuota(1.0).worst_stall_ms == 0.0


def test_without_a_cgroup_hierarchy_the_reason_is_one_line_and_opening_refuses(monkeypatch):
    monkeypatch.setattr(cpu_quota, "_mounts", lambda: [])
    reason = quota_unavailable_reason()
    assert reason is not None and reason.startswith("no CPU quota here: ") and "\n" not in reason
    with pytest.raises(QuotaUnavailable, match="no CPU quota here"):
        CpuQuota(0.5).open()


def test_an_unopened_quota_refuses_add_and_counters():
    quota = CpuQuota(0.5)
    with pytest.raises(RuntimeError, match="not open"):
        quota.add(1)
    with pytest.raises(RuntimeError, match="never opened"):
        quota.counters()
    quota.close()  # closing what was never opened does nothing


def test_counters_subtract_and_say_their_throttled_fraction():
    later, earlier = QuotaCounters(30, 12, 0.5, None), QuotaCounters(10, 2, 0.1, None)
    assert later - earlier == QuotaCounters(20, 10, pytest.approx(0.4), None)
    assert (later - earlier).throttled_fraction == 0.5
    assert math.isnan(QuotaCounters(0, 0, 0.0, 1.0).throttled_fraction)
