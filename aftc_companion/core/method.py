"""The one vocabulary of the diagnosis methods and the feature sets they read.

``ours``
    Features of e_l plus the gyro-witness features, the any-fault SPRT, the witness change
    test, 10 ms decisions, onset-traced identification, withdrawal, the innovation gate
    (each change documented in ``docs/diagnosis.md``).
``paper``
    The paper's Sec. 3 as printed: features of e_l only (Eq. 16), the auto sequential RF in
    the paper's mode (Algorithm 1), sizes from the RF identifiers at the decision, 20 ms hop.
``contrast``
    The paper's features and identifiers through the 0.1 s sliding-window decider, the
    contrast method of Tables 4-7.

The same names run from the command line (``--method``) and the daemon's settings to the
JSON documents. This module imports nothing, so settings and parsers can use it cheaply.
"""

from __future__ import annotations

import enum

__all__ = ["FeatureSet", "Method", "METHODS"]


class FeatureSet(str, enum.Enum):
    """Which features the classifier sees; also the name of a model set in ``models/``."""

    PAPER = "paper"
    WITNESS = "witness"


class Method(enum.StrEnum):
    """A diagnosis method; the value is its name on the command line and in JSON."""

    OURS = "ours"
    PAPER = "paper"
    CONTRAST = "contrast"

    @property
    def feature_set(self) -> FeatureSet:
        """The features its classifier reads."""
        return FeatureSet.WITNESS if self is Method.OURS else FeatureSet.PAPER


#: Every method, in the order the evaluation prints them.
METHODS: tuple[Method, ...] = (Method.PAPER, Method.CONTRAST, Method.OURS)
