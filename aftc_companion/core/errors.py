"""The core's own errors that callers catch without loading what raises them.

:class:`ModelArtifactError` is raised by the forest runtime and the artifact loader; the command
line catches it around every command, and importing the forest runtime just to name it would fix
the kernels' mode (:mod:`aftc_companion.core.kernels`) before ``aftc run`` chose it.
"""

from __future__ import annotations

__all__ = ["ModelArtifactError"]


class ModelArtifactError(ValueError):
    """A model artifact is missing, malformed, corrupt, or does not match its manifest."""
