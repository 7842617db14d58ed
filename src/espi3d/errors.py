"""Expected faults: errors the CLI reports as one line, without a traceback."""

from __future__ import annotations

from pathlib import Path


class Espi3dError(Exception):
    """An expected fault in the user's input or configuration.

    The CLI prints ``str(error)`` as one line and exits with status 2.

    Parameters
    ----------
    message : str
        What is wrong and, where it helps, what was expected.
    path : str or Path, optional
        The file or folder at fault; it is prefixed to the message.
    """

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class ExperimentError(Espi3dError):
    """An experiment folder that does not follow docs/experiment-format.md."""


class StageError(Espi3dError):
    """A pipeline stage that cannot proceed on the data it was given."""
