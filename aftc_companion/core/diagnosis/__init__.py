"""Streaming diagnosis and compensation of the pitch sensor (paper Sec. 3, Fig. 3, Eq. 22-26)."""

from aftc_companion.core.diagnosis.config import METHODS, DiagnoserConfig, ImuVoteConfig, Method, ModelFreeConfig, ReportMinimum
from aftc_companion.core.diagnosis.diagnoser import MODE_FREE, MODE_NOMINAL, MODE_OFF, WINDOW, Diagnoser, DiagnoserModels
from aftc_companion.core.diagnosis.status import Detection, DiagnoserOutput, DiagnosisEvent, FaultStatus, Observation, Revision

__all__ = [
    "METHODS",
    "MODE_FREE",
    "MODE_NOMINAL",
    "MODE_OFF",
    "WINDOW",
    "Detection",
    "Diagnoser",
    "DiagnoserConfig",
    "DiagnoserModels",
    "DiagnoserOutput",
    "DiagnosisEvent",
    "FaultStatus",
    "ImuVoteConfig",
    "Method",
    "ModelFreeConfig",
    "Observation",
    "ReportMinimum",
    "Revision",
]
