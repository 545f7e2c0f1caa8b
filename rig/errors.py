"""User-facing errors: each says which file, which field and what was expected.

The CLI turns any :class:`RigError` (and the calibration package's ``FormatError``) into its
message and a non-zero exit code; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from calibration.errors import FormatError


class RigError(Exception):
    """A mistake in the user's input or environment, reported without a traceback."""

    exit_code = 2


class ConfigError(RigError, FormatError):
    """A manifest or configuration file with a missing, unknown or ill-typed field.

    Args:
        source: the file (or other origin) the value came from.
        key: dotted path of the field inside it, e.g. ``cameras.wall.fps``; "" for the whole file.
        problem: what was wrong and what was expected, e.g. ``"expected a number > 0, got -5"``.
    """


class MediaError(RigError):
    """A video or image that cannot be opened, decoded or written."""


USER_ERRORS: tuple[type[Exception], ...] = (RigError, FormatError)
