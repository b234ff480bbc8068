"""Errors raised on bad user input. The CLI prints them as one line and exits non-zero."""

from __future__ import annotations

from pathlib import Path


class PrimocapError(ValueError):
    """A problem with what the user gave primocap (a file, a flag, a model).

    The message names the file (and line or frame where known) and what is wrong.
    """

    def __init__(self, message: str, path: str | Path | None = None, hint: str | None = None):
        self.path = None if path is None else str(path)
        self.hint = hint
        text = message if path is None else f"{path}: {message}"
        if hint:
            text = f"{text} ({hint})"
        super().__init__(text)
