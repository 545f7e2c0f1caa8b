"""nlos_core.errors: every user error of the code base survives pickling (``rig process --jobs N`` raises them in
worker processes), and an OSError reads as one line naming its file."""

from __future__ import annotations

import ast
import errno
import importlib
import inspect
import pickle
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from nlos_core.errors import ConfigError, UserError, os_error_text

REPO = Path(__file__).resolve().parents[3]
PACKAGES = ("nlos_core", "calibration", "rig", "model")


def _user_error_classes_by_ast() -> dict[str, str]:
    """-> {class name: module} of every class of the packages derived, directly or not, from UserError, read with
    ast (bases matched by name, to a fixed point), so that only those modules are imported, not torch and the like."""
    classes: list[tuple[str, list[str], str]] = []  # (name, base names, module)
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ClassDef):
                    bases = [ast.unparse(b).rsplit(".", 1)[-1] for b in node.bases]
                    classes.append((node.name, bases, ".".join(parts)))
    found = {"UserError": "nlos_core.errors"}
    while True:
        more = {name: module for name, bases, module in classes if name not in found and set(bases) & set(found)}
        if not more:
            return found
        found.update(more)


def _subclasses(cls: type) -> Iterator[type]:
    sub: type
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


def _user_errors() -> list[type[UserError]]:
    by_ast = _user_error_classes_by_ast()
    for module in set(by_ast.values()):
        importlib.import_module(module)
    found = [UserError, *(c for c in _subclasses(UserError) if c.__module__.split(".")[0] in PACKAGES)]
    assert {c.__name__: c.__module__ for c in found} == by_ast  # the walk and the imported classes agree
    return sorted(found, key=lambda c: f"{c.__module__}.{c.__qualname__}")


def _example(cls: type[UserError]) -> UserError:
    """An instance made through the class's own ``__init__``, each argument a distinct string (a number where the
    signature asks for an int, e.g. a signal's number)."""
    params = [p for p in inspect.signature(cls.__init__).parameters.values()
              if p.name != "self" and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if not params or params[0].kind == params[0].VAR_POSITIONAL:
        return cls(f"{cls.__name__}: the message")
    return cls(*[15 if p.annotation in (int, "int") else f"{cls.__name__}-{p.name}" for p in params])


def test_every_user_error_survives_a_pickle_round_trip() -> None:
    classes = _user_errors()
    names = {c.__name__ for c in classes}
    # The walk found those of every package, those with their own __init__ too.
    assert {"FormatError", "ConfigError", "MediaError", "SyncError", "PulseLightError", "PortBusy",
            "ModelConfigError", "ModelFileNotFoundError"} <= names
    for cls in classes:
        exc = _example(cls)
        exc.add_note("a note")
        back = pickle.loads(pickle.dumps(exc))
        assert type(back) is cls
        assert (str(back), back.args, back.__notes__) == (str(exc), exc.args, ["a note"]), cls
        assert vars(back) == vars(exc), cls
        assert back.exit_code == exc.exit_code


def _raise_config_error(path: str) -> None:
    raise ConfigError(path, "cameras.wall.fps", "expected a number > 0, got -5")


def test_a_config_error_raised_in_a_worker_process_arrives_whole() -> None:
    with ProcessPoolExecutor(max_workers=1) as pool:
        future = pool.submit(_raise_config_error, "lab/session.yaml")
        with pytest.raises(ConfigError) as info:
            future.result()
    assert (info.value.source, info.value.key) == ("lab/session.yaml", "cameras.wall.fps")
    assert str(info.value) == "lab/session.yaml: cameras.wall.fps: expected a number > 0, got -5"


def test_os_error_text_names_the_files() -> None:
    assert os_error_text(OSError(errno.ENOSPC, "No space left on device", "ds/x.npy")) == \
        "ds/x.npy: No space left on device"
    assert os_error_text(OSError(errno.EXDEV, "Invalid cross-device link", "a", None, "b")) == \
        "a -> b: Invalid cross-device link"
    assert os_error_text(OSError("problem writing element 5 to file")) == "problem writing element 5 to file"
