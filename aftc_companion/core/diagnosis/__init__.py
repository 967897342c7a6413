"""Streaming diagnosis and compensation of the pitch sensor (paper Sec. 3, Fig. 3, Eq. 22-26)."""

from aftc_companion.core.diagnosis.config import METHODS, DiagnoserConfig, Method
from aftc_companion.core.diagnosis.diagnoser import WINDOW, Detection, Diagnoser, DiagnoserModels, DiagnoserOutput, FaultStatus

__all__ = ["METHODS", "WINDOW", "Detection", "Diagnoser", "DiagnoserConfig", "DiagnoserModels", "DiagnoserOutput", "FaultStatus", "Method"]
