"""The telemetry log (``.tlog``): pymavlink's format, readable by MAVProxy and QGroundControl."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["TlogWriter"]


class TlogWriter:
    """pymavlink's telemetry log: a big-endian uint64 of wall-clock microseconds before each raw frame."""

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._fh: BinaryIO | None = open(self.path, "ab")
        self._clock = clock
        self.frames = 0

    def write(self, frame: bytes) -> None:
        if self._fh is None:
            return
        self._fh.write(struct.pack(">Q", int(self._clock() * 1e6)) + frame)
        self.frames += 1

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
