"""Provenance of a cached result: the digests of its inputs, settings, code and its own output files.

A stage writes ``<name>.provenance.json`` beside its outputs once they are complete. A later run reuses
the outputs only when :func:`why_stale` finds nothing: every input's content, the settings the stage reads,
the stage's code and every output file (so a hand-edited or damaged output is noticed) are as recorded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nlos_core.atomic import atomic_write
from nlos_core.config import differences
from nlos_core.digest import data_digest, file_digest
from nlos_core.errors import MediaError
from nlos_core.version import package_version

FORMAT = "nlos-rig provenance"


@dataclass(frozen=True)
class Record:
    """What one stage's result was made from.

    Attributes:
        stage: the stage's name, e.g. ``track``.
        code: digest of the stage's source code.
        inputs: input name -> file digest (``sha256:...``).
        settings: the settings the stage reads, as plain data.
        outputs: output file name (relative to the provenance file's folder) -> file digest.
    """

    stage: str
    code: str
    inputs: dict[str, str]
    settings: dict[str, Any]
    outputs: dict[str, str]

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "software": package_version(), "stage": self.stage, "code": self.code,
                "inputs": self.inputs, "settings": self.settings, "settings_digest": data_digest(self.settings),
                "outputs": self.outputs}


def record_path(folder: Path, stage: str) -> Path:
    return Path(folder) / f"{stage}.provenance.json"


def digests(files: dict[str, Path]) -> dict[str, str]:
    """Name -> file digest for each file."""
    return {name: file_digest(path) for name, path in files.items()}


def write_record(folder: Path, stage: str, code: str, inputs: dict[str, str], settings: dict[str, Any],
                 outputs: dict[str, Path]) -> Record:
    """Record a finished result (output digests are taken now, after the outputs were written)."""
    rec = Record(stage, code, inputs, settings, {name: file_digest(p) for name, p in outputs.items()})
    atomic_write(record_path(folder, stage), json.dumps(rec.to_json(), indent=1, sort_keys=True) + "\n")
    return rec


def read_record(folder: Path, stage: str) -> Record | None:
    """The recorded provenance, or None when there is none or it cannot be read."""
    path = record_path(folder, stage)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return Record(str(data["stage"]), str(data["code"]), dict(data["inputs"]), dict(data["settings"]),
                      dict(data["outputs"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def why_stale(folder: Path, stage: str, code: str, inputs: dict[str, str], settings: dict[str, Any],
              outputs: dict[str, Path]) -> str | None:
    """None when the recorded result can be reused as it is, else why not (for the user's log)."""
    rec = read_record(folder, stage)
    if rec is None:
        return "no earlier result" if not record_path(folder, stage).exists() else "its provenance file is unreadable"
    changed = sorted(k for k in set(inputs) | set(rec.inputs) if inputs.get(k) != rec.inputs.get(k))
    if changed:
        return "input changed: " + ", ".join(changed)
    if rec.settings != settings:
        return "settings changed: " + "; ".join(differences(rec.settings, settings))
    if rec.code != code:
        return "the stage's code changed"
    for name, path in outputs.items():
        if not path.is_file():
            return f"output {name} is missing"
        try:
            if file_digest(path) != rec.outputs.get(name):
                return f"output {name} was changed after it was written (edited or damaged)"
        except MediaError:
            return f"output {name} cannot be read"
    return None
