"""The one error type of the calibration formats: which file, which key, what was expected."""

from __future__ import annotations

from pathlib import Path


class FormatError(Exception):
    """A calibration or board file with a missing, unknown or ill-formed field.

    Args:
        source: the file (or other origin) the value came from.
        key: dotted path of the field inside it, e.g. ``camera_matrix.data``; "" for the whole file.
        problem: what was wrong and what was expected.
    """

    exit_code = 2

    def __init__(self, source: str | Path, key: str, problem: str) -> None:
        self.source = str(source)
        self.key = key
        self.problem = problem
        where = f"{self.source}: {key}" if key else self.source
        super().__init__(f"{where}: {problem}")
