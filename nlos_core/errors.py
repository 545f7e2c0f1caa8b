"""The one root of user-facing errors: each says which file, which field and what was expected.

The ``rig`` command turns any :class:`UserError` into its message and its ``exit_code``, without a
traceback; anything else is a bug and keeps its traceback. Every package (``calibration``, ``model``,
``rig``) raises these or subclasses of them.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """A mistake in the user's input or environment (a bad file, option, device or full disk)."""

    exit_code = 2


class FormatError(UserError):
    """A file with a missing, unknown or ill-formed field.

    Args:
        source: the file (or other origin, e.g. ``--set``) the value came from.
        key: dotted path of the field inside it, e.g. ``camera_matrix.data``; "" for the whole file.
        problem: what was wrong and what was expected, e.g. ``"expected a number > 0, got -5"``.
    """

    def __init__(self, source: str | Path, key: str, problem: str) -> None:
        self.source = str(source)
        self.key = key
        self.problem = problem
        where = f"{self.source}: {key}" if key else self.source
        super().__init__(f"{where}: {problem}")


class ConfigError(FormatError):
    """A manifest, configuration file or option with a missing, unknown or ill-typed field."""


class MediaError(UserError):
    """A video, image or output file that cannot be opened, decoded or written."""
