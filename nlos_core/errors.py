"""The one root of user-facing errors: each says which file, which field and what was expected.

The ``rig`` command turns any :class:`UserError` into its message and its ``exit_code``, without a
traceback; anything else is a bug and keeps its traceback. Every package (``calibration``, ``model``,
``rig``) raises these or subclasses of them. They survive pickling (``rig process --jobs N`` raises them in worker
processes), whatever their ``__init__`` takes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def _rebuild(cls: type[UserError], args: tuple[Any, ...]) -> UserError:
    """Unpickle a user error without calling its ``__init__`` (whose arguments need not be its ``args``)."""
    base: type[BaseException] = OSError if issubclass(cls, OSError) else Exception  # the builtin that lays it out
    exc = base.__new__(cls, *args)
    exc.args = args
    return exc


class UserError(Exception):
    """A mistake in the user's input or environment (a bad file, option, device or full disk)."""

    exit_code = 2

    def __reduce__(self) -> tuple[Any, ...]:
        # Exception's own reduce calls cls(*self.args), which fails for FormatError(source, key, problem) and the
        # like: a worker's error would then break the whole process pool and lose its message.
        return _rebuild, (type(self), self.args), self.__dict__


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


def os_error_text(exc: OSError) -> str:
    """An OSError as one line naming its file(s): ``FILE: STRERROR`` (e.g. ``out/x.npy: No space left on device``)."""
    why = exc.strerror or str(exc)
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    return f"{' -> '.join(names)}: {why}" if names else why


def error_text(exc: UserError | OSError) -> str:
    """A user error's message, or an OSError as :func:`os_error_text` (one line naming the file)."""
    return os_error_text(exc) if isinstance(exc, OSError) and not isinstance(exc, UserError) else str(exc)
