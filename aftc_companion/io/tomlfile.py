"""Configuration files: TOML read into a dict, and pydantic's first error as one line."""

from __future__ import annotations

import os
from typing import Any

__all__ = ["read_toml", "validation_line"]


def read_toml(path: str | os.PathLike[str], label: str) -> dict[str, Any]:
    """The TOML file at ``path`` as a dict; ValueError ``"{label}: why"`` when it cannot be read
    or parsed (``label`` names the file as the caller's errors do, e.g. ``config PATH``)."""
    import tomllib

    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise ValueError(f"{label}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{label}: {exc}") from None


def validation_line(exc) -> str:
    """A pydantic ``ValidationError``'s first error as ``where: message`` (``config`` for the
    model as a whole)."""
    err = exc.errors()[0]
    return f"{'.'.join(str(p) for p in err['loc']) or 'config'}: {err['msg']}"
