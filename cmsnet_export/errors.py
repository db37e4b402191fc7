"""The one error type users see.

Every expected failure (bad recipe, corrupt frame, mismatching checkpoint, …) is raised as a
:class:`CmsnetError` so the CLI can print one clear line and exit non-zero instead of a traceback.
"""

from __future__ import annotations

from pathlib import Path


class CmsnetError(Exception):
    """An error caused by the user's input, worded for the user."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = str(path) if path is not None else None
        super().__init__(f"{self.path}: {message}" if self.path else message)
        self.message = message


class DataError(CmsnetError):
    """A Kamino file or tree that cannot be used."""


class RecipeError(CmsnetError):
    """A recipe that does not validate or cannot run."""


class CheckpointError(CmsnetError):
    """A checkpoint that is missing, untrusted or does not match its arrangement."""
