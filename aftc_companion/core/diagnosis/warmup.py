"""Every path of the diagnosis run once on synthetic samples, before anything flies.

:func:`warm_up` feeds a throwaway :class:`~aftc_companion.core.diagnosis.Diagnoser` each
engine's stream (the nominal engine at the models' rate, with the applied control; the
model-free engine at 250 Hz without it) past its warm-up, its baseline and some decisions,
then through a confirmed 2 deg hard-over: the first call of each compiled kernel compiles it,
or loads it from numba's cache (0.1-2 s each), which must not happen in flight (it did: on a
fresh install the first decision stalled the daemon and the samples lost in the stall
cascaded into false detections; the first real fault stalled it 0.2 s; beside a px4 stream the
model-free kernels compiled on the first samples, 544 answers too late). With the kernels built
ahead of time nothing compiles, and the warm-up only touches the Python paths once.

:func:`warm_up_digest` runs the very same streams and returns a SHA-256 of everything they
produced (the pitch answered, the status, the class probabilities, the events): ``aftc warm-up``
compares the digest of the ahead-of-time kernels with that of numba's JIT before it keeps them.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Callable

from aftc_companion.core.diagnosis.config import DiagnoserConfig
from aftc_companion.core.diagnosis.diagnoser import Diagnoser, DiagnoserModels
from aftc_companion.core.diagnosis.status import DiagnoserOutput
from aftc_companion.core.feature_sets import HISTORY_SAMPLES
from aftc_companion.core.samples import ImuSample

__all__ = ["warm_up", "warm_up_digest", "FREE_RATE_HZ"]

#: The model-free stream's rate in the warm-up (PX4's usual; the kernels do not depend on it).
FREE_RATE_HZ = 250.0
_FAULT_RAD = math.radians(2.0)


def _streams(models: DiagnoserModels | None, config: DiagnoserConfig, on_output: Callable[[Diagnoser, DiagnoserOutput], None]) -> tuple[int, int]:
    """Both engines' streams through fresh diagnosers; (decisions run, faults confirmed)."""
    decisions = faults = 0
    ours = config.method.value == "ours"
    if ours and config.model != "auto":  # both engines, whichever this daemon's stream will pick
        config = config.model_copy(update={"model": "auto"})
    # the nominal engine: past its warm-up, its witness baseline and two decisions, then a
    # 2 deg hard-over for 0.6 s (confirmation, identification, compensation); not without the
    # forests (a daemon that loads them when a stream with the applied control comes)
    if models is not None:
        d = Diagnoser(models, config)
        cfg = d.config
        n = round(cfg.warmup_s * cfg.models_rate_hz) + HISTORY_SAMPLES + 200 + 2 * cfg.hop_samples
        for k in range(n + 600):
            w = 1e-4 * math.sin(0.1 * k)
            bias = _FAULT_RAD if k >= n else 0.0
            out = d.update(ImuSample(k * 1e-3, 0.17 + w + bias, 0.0, 0.0, 0.0, 1e-2 * math.cos(0.1 * k), 0.0, 0.0, 0.0, -9.81, 0.17, 0.0))
            on_output(d, out)
            if d.decision_pending:
                on_output(d, DiagnoserOutput(None, d.status, tuple(d.run_pending())))
                decisions += d.status.probabilities is not None
        faults += sum(det.kind.is_fault for det in d.detections)
    # the model-free engine (no applied control): past its baseline, then the same hard-over
    free = Diagnoser(models, config)
    dt = 1.0 / FREE_RATE_HZ
    m = round((free.config.warmup_s + free.config.model_free.baseline_s + 1.0) * FREE_RATE_HZ)
    for k in range(m + round(0.6 * FREE_RATE_HZ)):
        t = k * dt
        wave = 1e-3 * math.sin(2.0 * t) + 2e-6 * math.sin(1.7 * k)  # never an exact repeat: no stuck sensor
        bias = _FAULT_RAD if k >= m else 0.0
        out = free.update(ImuSample(t, 0.17 + wave + bias, 0.0, 0.0, 0.0, 2e-3 * math.cos(2.0 * t), 0.0, 0.0, 0.0, -9.81, math.nan, math.nan))
        on_output(free, out)
    faults += sum(det.kind.is_fault for det in free.detections)
    return decisions, faults


def warm_up(models: DiagnoserModels | None, config: DiagnoserConfig) -> int:
    """Run both engines' streams once (see the module docstring; without ``models`` the
    model-free one only); returns the nominal engine's decisions. RuntimeError when no decision
    ran or a stream confirmed no fault: then some kernel would still compile in flight."""
    decisions, faults = _streams(models, config, lambda d, out: None)
    if models is not None and decisions == 0:
        raise RuntimeError("the warm-up ran no decision: the kernels would compile in flight")
    if models is not None and faults < 2 and config.method.value == "ours":
        raise RuntimeError("the warm-up confirmed a fault in fewer than both engines: the confirmation's kernels would compile in flight")
    if faults < 1:
        raise RuntimeError("the warm-up confirmed no fault: the confirmation's kernels would compile in flight")
    return decisions


def warm_up_digest(models: DiagnoserModels, config: DiagnoserConfig) -> str:
    """SHA-256 (hex) of everything the warm-up's streams produced, bit for bit."""
    h = hashlib.sha256()
    pack = struct.Struct("<d").pack

    def record(d: Diagnoser, out: DiagnoserOutput) -> None:
        theta = out.theta_aftc_rad
        h.update(b"-" if theta is None else pack(theta))
        st = out.status
        h.update(f"{st.kind.value}|{st.mode}|{st.gated}|{st.compensating}|{st.size_est!r}|{st.confidence!r}".encode())
        if st.probabilities is not None:
            h.update(b"".join(pack(float(p)) for p in st.probabilities))
        for ev in out.events:
            h.update(repr(ev).encode())

    _streams(models, config, record)
    return h.hexdigest()
