"""The running state of one diagnosis: tracker, decider, signal histories, compensation, record.

The orchestrator (:class:`~aftc_companion.core.diagnosis.Diagnoser`) and the method
(:mod:`~aftc_companion.core.diagnosis.methods`) work on it; nothing else does.
"""

from __future__ import annotations

import numpy as np

from aftc_companion.core.decision import Decider, SequentialDecider, SlidingWindowDecider
from aftc_companion.core.diagnosis.compensation import CompensationChain
from aftc_companion.core.diagnosis.config import DiagnoserConfig
from aftc_companion.core.diagnosis.status import Detection
from aftc_companion.core.history import History
from aftc_companion.core.tracker import ResidualTracker

__all__ = ["HISTORY_CAPACITY", "Signals", "DiagnosisState"]

#: Samples each history keeps: the 1 s witness baseline, the onset search and the
#: 0.3 s identification all fit, with room to spare (4.1 s at 1 kHz).
HISTORY_CAPACITY = 4096


class Signals:
    """Per-sample histories, addressed by sample index (a recorder: no algorithm here).

    ``el`` the LESO residual e_l (Eq. 15), ``y`` the measurement as the tracker saw it
    (compensated, or the witness while stuck), ``nu`` the witness innovation, ``cf`` the
    witness pitch, ``rate`` the Euler pitch rate from the gyro, ``raw`` the measured pitch.
    """

    #: Rows of :attr:`bank`, in :meth:`push`'s order.
    EL, Y, NU, CF, RATE, RAW = range(6)

    def __init__(self, capacity: int = HISTORY_CAPACITY) -> None:
        #: the six histories' buffers as one array (one row each), so that one compiled call
        #: pushes a sample into all of them (:meth:`pushed` then counts it)
        self.bank = np.zeros((6, 2 * capacity))
        self.el = History(capacity, buffer=self.bank[self.EL])
        self.y = History(capacity, buffer=self.bank[self.Y])
        self.nu = History(capacity, buffer=self.bank[self.NU])
        self.cf = History(capacity, buffer=self.bank[self.CF])
        self.rate = History(capacity, buffer=self.bank[self.RATE])
        self.raw = History(capacity, buffer=self.bank[self.RAW])
        self._all = (self.el, self.y, self.nu, self.cf, self.rate, self.raw)

    def pushed(self) -> None:
        """Count one sample that a kernel wrote into every row of :attr:`bank` at the next
        index (``count % capacity`` and ``capacity`` further on, as :meth:`History.push`)."""
        for h in self._all:
            h.count += 1

    def push(self, el: float, y: float, nu: float, cf: float, rate: float, raw: float) -> None:
        self.el.push(el)
        self.y.push(y)
        self.nu.push(nu)
        self.cf.push(cf)
        self.rate.push(rate)
        self.raw.push(raw)


class DiagnosisState:
    """Everything one diagnosis holds between samples (see the module docstring)."""

    def __init__(self, config: DiagnoserConfig) -> None:
        self.tracker = ResidualTracker(config.tracker)
        self.decider: Decider = SequentialDecider(config.sequential) if config.decision == "sequential" else SlidingWindowDecider(config.sliding)
        self.signals = Signals()
        self.chain = CompensationChain()
        self.dt_s = config.tracker.dt_s
        self.k = 0  # samples accepted so far; the newest has index k - 1
        self.stuck = False  # the measurement is replaced by the gyro witness
        self.holdoff_until = 0  # no decision before this sample index
        self.start_holdoff = 0  # the start's hold-off (warmup_s of samples): holdoff_until at k = 0
        self.hold_off_checked = False  # the method has looked back over the ended hold-off
        self.detections: list[Detection] = []  # the record, revisions applied

    def record(self, detection: Detection) -> int:
        """Add a detection to the record; returns its index."""
        self.detections.append(detection)
        return len(self.detections) - 1

    def rewrite_since(self, onset: int, y_new: np.ndarray) -> None:
        """Rewrite the measurement history since ``onset`` (to compensated values, or back), and
        move nu and the measured-system observer with it."""
        k = self.k - 1
        sig = self.signals
        shift = np.asarray(y_new) - sig.y.range(onset, k + 1)
        sig.y.assign(onset, y_new)
        sig.nu.assign(onset, sig.nu.range(onset, k + 1) + shift)
        self.tracker.shift_measured_observer(float(shift[-1]))
