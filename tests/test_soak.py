"""Soak: the vehicle and the daemon as processes in real time for half an hour (slow suite).

``AFTC_SOAK_S`` sets the flight's length (default 1800 s). A 2 deg hard-over starts at a third
of it, and a 20 deg outlier (one sample) comes every eighth of it, before and after the
hard-over. Every 10 s the daemon's resident memory is read from /proc. Held at the end: both
processes lived to the end and stopped cleanly; every fault was detected at its onset (within
0.1 s), once, as itself; a false alarm (one was measured in 30 min of steady flight before
issue 23, still there at the soak's 8 deg, docs/robustness.md) is withdrawn within a second; every decision of the schedule was taken but those held off after
the start and after each detection, and the vehicle flew at least 99.9 % of its steps on the
companion's pitch (an answer too late for its step is not flown); no handler error, no bad
frame, no sample missing, at most 0.1 % of the frames lost on the way, and the daemon's memory
after its first two minutes grew by less than 10 MB (a leak of 100 bytes a sample would be
180 MB).
"""

from __future__ import annotations

import math
import os
import time

import pytest

from aftc_companion.io.processes import memory_mb, read_summary, start_pair

from tests.mavlink_peers import free_udp_port

pytestmark = pytest.mark.slow

SOAK_S = float(os.environ.get("AFTC_SOAK_S", "1800"))


def test_half_an_hour_in_real_time(tmp_path):
    fault_t = round(SOAK_S / 3, 3)
    outliers = [round(SOAK_S * i / 8, 3) for i in range(1, 8) if i != 3]  # an eighth apart; the third is near the hard-over
    faults = [f"hard_over:2@{fault_t:g}"] + [f"outlier:{20 if i % 2 else -20}@{t:g}" for i, t in enumerate(outliers)]
    ports = {k: free_udp_port() for k in ("onboard", "onboard_local", "gcs")}
    pair = start_pair(
        tmp_path, vehicle_args=["--duration", f"{SOAK_S:g}", *(a for f in faults for a in ("--fault", f)), "--log-level", "warning"],
        onboard_port=ports["onboard"], onboard_local_port=ports["onboard_local"], gcs_port=ports["gcs"], gcs_local_port=0,
        trace=False,
    )
    rss: list[tuple[float, float]] = []
    try:
        t0 = time.monotonic()
        while pair.vehicle.proc.poll() is None and time.monotonic() - t0 < SOAK_S + 120:
            mb = memory_mb(pair.daemon.proc.pid)["rss"]
            if math.isfinite(mb):
                rss.append((time.monotonic() - t0, mb))
            time.sleep(10.0)
        assert pair.vehicle.wait(60) == 0
        assert pair.daemon.stop() == 0
    finally:
        pair.close()
    v, d = read_summary(pair.vehicle_summary_path, "vehicle"), read_summary(pair.daemon_summary_path, "companion")
    vs, ds = v["stats"], d["stats"]
    print(f"soak {SOAK_S:g} s: steps {vs['steps']}, on correction {vs['steps_on_correction']}, samples {ds['samples']}, "
          f"missing {ds.get('samples_missing')}, detections {[x['kind'] for x in d['detections']]}, "
          f"daemon rss {rss[0][1] if rss else None:.0f} -> {rss[-1][1] if rss else None:.0f} MB")
    dets = d["detections"]
    # every fault: detected at its onset as itself, once
    onsets = sorted([(fault_t, "hard_over")] + [(t, "outlier") for t in outliers])
    found = [x for x in dets if x["kind"] != "normal" and x["kind"] != "slow_varying"]
    assert [x["kind"] for x in found] == [k for _, k in onsets], found
    for (t, _), x in zip(onsets, found):
        assert 0 <= x["t_s"] - t < 0.1, x
    # a false alarm may come (measured: one in 30 min of steady flight, docs/robustness.md),
    # but none may stand: each is withdrawn within a second, as noise
    false = [x for x in dets if x["kind"] == "slow_varying"]
    withdrawals = [x["t_s"] for x in dets if x["kind"] == "normal" and x["withdrawn"] == "slow_varying"]
    for x in false:
        assert any(0 < t - x["t_s"] < 1.0 for t in withdrawals), f"a false {x['kind']} at {x['t_s']:.3f} s stood"
    print(f"faults: {len(found)} of {len(onsets)} detected at their onsets as themselves; false alarms: {len(false)} in {SOAK_S:g} s, each withdrawn")
    # no decision lost: the schedule's points, but those of the start's hold-off and of the hold-off after each detection
    held_off = (1000 + len([x for x in dets if x["kind"] != "normal"]) * 200 + 200) // 10
    assert ds["decisions_expected"] - held_off <= ds["decisions"] <= ds["decisions_expected"], (ds["decisions"], ds["decisions_expected"])
    assert ds["samples_missing"] == 0 and ds["gaps"] == 0
    assert vs["steps_on_correction"] >= 0.999 * vs["steps"]
    assert ds["handler_errors"] == 0 and ds["bad_frames"] == 0
    assert ds["frames_lost"] <= 0.001 * ds["frames_in"]  # at most 0.1 % lost on the way (a busy machine drops some)
    settled = [mb for t, mb in rss if t >= 120.0]
    assert len(settled) >= 2, "the flight was too short to judge the memory"
    assert max(settled) - settled[0] < 10.0, f"daemon memory grew {settled[0]:.0f} -> {max(settled):.0f} MB"
