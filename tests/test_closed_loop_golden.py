"""Bit-for-bit guard of the closed loop: fixed runs against digests taken before the issue-8 redesign.

``tests/data/closed_loop_golden.json`` was written by the code of commit 9be3710 (before the
layers and the diagnoser split): for each case the SHA-256 of the whole trace (every column of
every step, float64) and the detections JSON. A refactoring that changes one bit of the
arithmetic of the plant, the firmware, the tracker, the features, the forests or the
diagnoser's decisions fails here. The cases cover every method and fault class, sequential
faults (Table 8), a re-read detection, a withdrawal and held-out scenarios with gusts.

The numbers are those of this machine kind (x86_64, numba's LLVM, onnxruntime's CPU kernels).
A deliberate change of behaviour regenerates the file (``python -m tests.closed_loop_golden``)
and says why in its commit.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .closed_loop_golden import GOLDEN_PATH, run_case

GOLDEN = json.loads(Path(GOLDEN_PATH).read_text(encoding="utf-8"))["cases"]


@pytest.mark.parametrize("case", GOLDEN, ids=[c["name"] for c in GOLDEN])
def test_closed_loop_is_bit_for_bit_unchanged(case, golden_models):
    trace_sha256, detections = run_case(case, golden_models)
    # the record gained the diagnosed sensor (issue 21) after the golden was written: always the pitch here
    assert all((d.pop("sensor"), d.pop("imu")) == ("pitch", None) for d in detections)
    assert detections == case["detections"]
    assert trace_sha256 == case["trace_sha256"]
