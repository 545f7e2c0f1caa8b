"""Setting keys of ``session.yaml`` in place, keeping every other byte (comments, layout, key order).

The file is composed with ruamel.yaml, which knows where each value starts and ends in the text; only the
text of the values being set is replaced (a missing key is added as one line in its mapping), so comments and
the layout of everything else stay exactly as the user wrote them. The result is loaded as a session under a
temporary name before it replaces session.yaml (a value the schema refuses leaves the file unchanged).

Every edit of session.yaml (the takes that ``rig record`` / ``rig import`` add, the regions and settings that
``rig preview`` sets) holds the session folder's lock (:func:`manifest_lock`, :mod:`nlos_core.lock`), so two
commands editing it at once cannot lose each other's change.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import shlex
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML
from ruamel.yaml.error import YAMLError
from ruamel.yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from nlos_core import lock
from nlos_core.atomic import atomic_path, partial_path
from nlos_core.config import parse_yaml
from nlos_core.errors import ConfigError
from rig.session.manifest import Session, load_session, manifest_path

log = logging.getLogger(__name__)

#: How long an edit of session.yaml waits for another command's edit to finish (edits take milliseconds).
MANIFEST_LOCK_WAIT_S = 10.0

KeyPath = tuple[str, ...]


@contextlib.contextmanager
def manifest_lock(folder: Path, *, command: str | None = None) -> Iterator[Path]:
    """Hold the session folder's lock (``FOLDER/.lock``) while session.yaml is edited -> the lock file's path."""
    with lock.exclusive(Path(folder), command=command or shlex.join(["rig", *sys.argv[1:]]),
                        wait_s=MANIFEST_LOCK_WAIT_S, hint="another rig command is editing session.yaml") as path:
        yield path


def format_value(value: Any) -> str:
    """A Python value -> its YAML text in flow style (one line): ``[1, 2]``, ``{square_px: [0, 0, 9]}``, ``null``."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"not a finite number: {value}")
        text = repr(round(value, 6))
        return text
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid YAML double-quoted scalar
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}: {format_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, Sequence):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    raise TypeError(f"cannot write a {type(value).__name__} to session.yaml")


def _compose(text: str, path: Path) -> Node:
    try:
        node = YAML().compose(text)
    except YAMLError as exc:
        raise ConfigError(path, "", f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(node, MappingNode):
        raise ConfigError(path, "", "expected a mapping at the top level")
    return node


def _child(node: MappingNode, key: str) -> tuple[ScalarNode, Node] | None:
    for k, v in node.value:
        if isinstance(k, ScalarNode) and k.value == key:
            return k, v
    return None


def _line_start(text: str, index: int) -> int:
    return text.rfind("\n", 0, index) + 1


_TAIL = re.compile(r"(?:\n[ \t]*(?:#[^\n]*)?)*\n?[ \t]*\Z")


def _replace_value(text: str, key: ScalarNode, value_node: Node, value: Any) -> str:
    start, end = value_node.start_mark.index, value_node.end_mark.index
    if isinstance(value_node, MappingNode) and not value_node.flow_style and isinstance(value, Mapping) and value:
        # A block mapping stays a block: one line per key at its indentation; the comment lines after it stay.
        span = text[start:end]
        m = _TAIL.search(span)
        keep = span[m.start():] if m else ""
        indent = " " * value_node.start_mark.column
        body = f"\n{indent}".join(f"{k}: {format_value(v)}" for k, v in value.items())
        return text[:start] + body + keep + text[end:]
    if isinstance(value_node, (MappingNode, SequenceNode)) and not value_node.flow_style:
        # A block collection replaced by a flow value: the value moves onto the key's line (after which the comment
        # that was there stays); the comment lines after the block stay.
        span = text[start:end]
        m = _TAIL.search(span)
        keep = span[m.start():] if m else ""
        colon = text.index(":", key.end_mark.index) + 1
        comment = re.search(r"#[^\n]*", text[colon:start])
        note = f"  {comment.group(0)}" if comment else ""
        return text[:colon] + " " + format_value(value) + note + keep + text[end:]
    new = format_value(value)
    gap = re.match(r"[ \t]+(?=#)", text[end:])
    if gap:  # keep the comment after the value in its column where the new value leaves room
        width = len(gap.group(0)) - (len(new) - (end - start))
        return text[:start] + new + " " * max(1, width) + text[end + len(gap.group(0)):]
    return text[:start] + new + text[end:]


def _insert_key(text: str, parent: MappingNode, key: str, value: Any) -> str:
    if parent.flow_style:
        close = text.rindex("}", 0, parent.end_mark.index)
        sep = ", " if parent.value else ""
        return text[:close] + f"{sep}{key}: {format_value(value)}" + text[close:]
    if not parent.value:
        raise ValueError("an empty block mapping")
    first_key = parent.value[0][0]
    indent = " " * first_key.start_mark.column
    last_value = parent.value[-1][1]
    # After the last entry's own line (or block), before any comment lines that follow it.
    span = text[last_value.start_mark.index:last_value.end_mark.index]
    m = _TAIL.search(span)
    cut = last_value.start_mark.index + (m.start() if m else len(span))
    eol = text.find("\n", cut)
    eol = len(text) if eol < 0 else eol
    return text[:eol] + f"\n{indent}{key}: {format_value(value)}" + text[eol:]


def set_text_value(text: str, key_path: KeyPath, value: Any, *, path: Path = Path("session.yaml")) -> str:
    """The YAML ``text`` with the value at ``key_path`` set to ``value`` (added where missing); nothing else changes.

    A missing intermediate mapping is added as a flow mapping holding the rest of the path.
    """
    node: Node = _compose(text, path)
    for depth, key in enumerate(key_path):
        if not isinstance(node, MappingNode):
            raise ConfigError(path, ".".join(key_path[:depth]), "expected a mapping here to set "
                                                               f"{'.'.join(key_path)}")
        found = _child(node, key)
        if found is None:
            rest: Any = value
            for k in reversed(key_path[depth + 1:]):
                rest = {k: rest}
            return _insert_key(text, node, key, rest)
        k_node, v_node = found
        if depth == len(key_path) - 1:
            return _replace_value(text, k_node, v_node, value)
        if isinstance(v_node, ScalarNode) and v_node.value in ("", "null", "~", "Null", "NULL"):
            rest = value
            for k in reversed(key_path[depth + 1:]):
                rest = {k: rest}
            return _replace_value(text, k_node, v_node, rest)
        node = v_node
    raise ValueError("empty key path")


def validate_and_replace(path: Path, new_text: str, *, what: str = "") -> Session:
    """Replace session.yaml by ``new_text`` only if that loads as a session (checked under the temporary name)."""
    partial = partial_path(path)
    try:
        with atomic_path(path) as tmp:
            tmp.write_text(new_text, encoding="utf-8")
            sess = load_session(tmp)
    except ConfigError as exc:  # name the real manifest, not the temporary file
        source = path if exc.source == str(partial) else exc.source
        raise ConfigError(source, exc.key, f"{exc.problem} (session.yaml left unchanged)") from None
    object.__setattr__(sess, "folder", path.parent)
    if what:
        log.info("set %s in %s", what, path)
    else:
        log.info("registered take %s in %s", sess.takes[-1].name if sess.takes else "?", path)
    return sess


def set_session_keys(session: Path, values: Mapping[KeyPath, Any], *, command: str | None = None) -> Session:
    """Set ``values`` ({("cameras", "wall", "pulse_roi_px"): [x, y, w, h], ...}) in session.yaml -> the Session.

    Under the session's lock; the new text must load as a session (ConfigError naming the key otherwise, and
    session.yaml is left unchanged).
    """
    path = manifest_path(Path(session))
    with manifest_lock(path.parent, command=command):
        text = path.read_text(encoding="utf-8")
        new_text = text
        for key_path, value in values.items():
            new_text = set_text_value(new_text, key_path, value, path=path)
        parse_yaml(new_text, path)  # an edit that broke the YAML is named against session.yaml itself
        sess = validate_and_replace(path, new_text, what=", ".join(".".join(k) for k in values))
    return sess


__all__ = ["MANIFEST_LOCK_WAIT_S", "format_value", "manifest_lock", "set_session_keys", "set_text_value",
           "validate_and_replace"]
