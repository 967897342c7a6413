"""Late starts swept over the harm suite's faults (slow suite, in process).

Every bias and gain fault of ``aftc evaluate --suite harm``'s 210 scenarios, each flown with a
diagnoser started from 0.7 s before its onset to 0.9 s after it (17 start times 0.1 s apart,
most of them with the onset inside the start's 1 s hold-off), against the same flight without
a companion: never more than ``WORSE_LIMIT`` worse. The harm suite's own late starts come
0.3-0.9 s after the onset; this sweep is where a fault begins while the new diagnosis cannot
yet decide and its witness takes the fault in (48 of 1377 starts were 1.08-1.63 x worse before
``OursMethod.hold_off_ended``). ``-s`` prints the figures.
"""

from __future__ import annotations

import statistics

import pytest

from aftc_companion.io.models import load_models
from aftc_companion.research.harm import FLIGHT_S, WORSE_LIMIT, harm_scenario

from tests.test_diagnoser import _late_flight

pytestmark = pytest.mark.slow


def test_late_starts_around_an_onset_never_fly_worse():
    models = load_models("ours")
    n = round(FLIGHT_S * 1000)
    scenarios = [sc for sc in map(harm_scenario, range(210)) if sc["fault"] and sc["fault"].split(":")[0] in ("hard_over", "slow_varying")]
    ratios, worst = [], (0.0, None)
    for sc in scenarios:
        onset = float(sc["fault"].split("@")[1])
        without, _ = _late_flight(models, sc["seed"], sc["fault"], None, n)
        for i in range(17):
            t0 = round(onset - 0.7 + 0.1 * i, 3)
            with_, dets = _late_flight(models, sc["seed"], sc["fault"], t0, n)
            r = with_ / without
            ratios.append(r)
            if r > worst[0]:
                worst = (r, (sc["run"], sc["fault"], t0, [(d.kind.label, d.size_est) for d in dets]))
    over = sum(r > WORSE_LIMIT for r in ratios)
    print(
        f"\nlate starts: {len(ratios)} flights ({len(scenarios)} faults x 17 start times), median ratio {statistics.median(ratios):.3f}, "
        f"better than without {sum(r < 0.95 for r in ratios)}, beyond {WORSE_LIMIT} x {over}; worst {worst[0]:.3f} {worst[1]}"
    )
    assert over == 0, worst
