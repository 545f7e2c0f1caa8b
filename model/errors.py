"""Errors of the model package that are the user's mistake (a bad file, option or dataset), not a bug.

``ModelInputError`` is a ``ValueError`` so that library callers can catch it as one; the ``rig`` CLI turns it
(a :class:`nlos_core.errors.UserError`) into a message and exit code 2 without a traceback, while any
other exception keeps its traceback.
"""

from __future__ import annotations

from nlos_core.errors import ConfigError, UserError


class ModelInputError(UserError, ValueError):
    """A user mistake: the message names the file (or option), the key and what was expected."""


class ModelFileNotFoundError(ModelInputError, FileNotFoundError):
    """A file the user named (dataset clip, config, checkpoint, weights) does not exist."""


class ModelConfigError(ConfigError, ModelInputError):
    """A training configuration (file or option) with an unknown, missing or ill-typed key.

    A :class:`~nlos_core.errors.ConfigError` (with ``source``, ``key`` and ``problem``) raised by the shared
    strict loader, that is also a :class:`ModelInputError` for callers of the model package.
    """


class TrainingInterrupted(UserError):  # noqa: N818  (not an error: the run stopped as asked)
    """Training stopped by a signal (Ctrl-C: SIGINT, a cluster's pre-emption: SIGTERM) after saving where it was.

    ``exit_code`` is 128 + the signal's number (130, 143), as a shell reports a process ended by it.
    """

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum
