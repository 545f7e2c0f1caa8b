"""The packaged dataset (contract: the public NLOS-Track layout): its one writer and reader.

```
DATASET/
  manifest.json                 every clip: source, frame ranges, checks, checksums; the configuration
  real-shot/NNNN/
    video_128.npy               uint8 (3, T, 128, 128): RGB, then time
    video_128_f16.npy           optional float16 (3, T, 128, 128), grey levels 0..255 before rounding
    route.mat                   route (T, 2) = (x / W, y / D); map_size (1, 2) = [W, D]; and more
```
A clip folder is written as ``NNNN.partial`` and renamed when every file in it is complete, so an
interrupted run never leaves a clip that looks whole. manifest.json is rewritten (atomically) after
every take; a clip folder not in it is not part of the dataset. Each take's entry holds the content digest
of what its clips were made from: :func:`kept_prefix` and :func:`drop_takes_after` keep the takes that are
unchanged and intact (clip file sizes, ``bytes``; every byte when asked), and forget the rest. A manifest is
checked as it is read (:func:`check_manifest`: ids, file names, fields), before any file is read or deleted, so
a crafted one cannot reach outside ``real-shot/``; :func:`verify` also reports what the manifest does not list and
how the last run ended (its ``run``).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

from nlos_core import lock
from nlos_core.atomic import atomic_write
from nlos_core.config import differences
from nlos_core.digest import file_digest, hash_bytes_of
from nlos_core.errors import ConfigError, MediaError
from nlos_core.version import package_version
from rig.package.alias import ALIAS, alias_problems, held_mode

log = logging.getLogger(__name__)

SUBSET = "real-shot"
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Clip:
    """One clip's content. Axis order: video (channel, time, y, x); route (time, coordinate).

    Attributes:
        video: (3, T, S, S) uint8 RGB.
        video_f16: (3, T, S, S) float16 or None.
        route_m: (T, 2) room x, y in metres at each wall frame's mid-exposure.
        z_m: (T,) head height.
        interpolated: (T,) bool: the point rests on a filled-in ceiling frame.
        t_s: (T,) seconds since the clip's first frame (wall clock, nominal rate).
        map_size_m: (W, D).
        source: session, take and frame ranges.
    """

    video: np.ndarray
    video_f16: np.ndarray | None
    route_m: np.ndarray
    z_m: np.ndarray
    interpolated: np.ndarray
    t_s: np.ndarray
    map_size_m: tuple[float, float]
    source: dict[str, Any]


def write_clip(folder: Path, clip: Clip) -> dict[str, str]:
    """Write one clip folder (via ``<folder>.partial``) -> {file name: sha256}."""
    T = clip.video.shape[1]
    if clip.video.dtype != np.uint8 or clip.video.ndim != 4 or clip.video.shape[0] != 3:
        raise ValueError(f"video must be uint8 (3, T, S, S), got {clip.video.dtype} {clip.video.shape}")
    if clip.route_m.shape != (T, 2):
        raise ValueError(f"route_m must be ({T}, 2), got {clip.route_m.shape}")
    W, D = clip.map_size_m
    route = np.column_stack([clip.route_m[:, 0] / W, clip.route_m[:, 1] / D])
    f16 = clip.video_f16
    files: dict[str, Callable[[], list[bytes | memoryview]]] = {"video_128.npy": lambda: npy_parts(clip.video)}
    if f16 is not None:
        files["video_128_f16.npy"] = lambda: npy_parts(f16)
    files["route.mat"] = lambda: [mat_bytes({
        "route": route, "map_size": np.array([[W, D]], dtype=np.float64), "route_m": clip.route_m,
        "z_m": clip.z_m, "t_s": clip.t_s, "interpolated": clip.interpolated.astype(np.uint8),
        "source": json.dumps(clip.source)})]
    tmp = folder.with_name(folder.name + ".partial")
    current = tmp
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        sums: dict[str, str] = {}
        for name, content in files.items():
            current = tmp / name
            digest = hashlib.sha256()
            with current.open("wb") as fh:
                for part in content():
                    fh.write(part)
                    digest.update(part)  # the bytes just written: no second read of the file
            sums[name] = digest.hexdigest()
        current = tmp
        sums = dict(sorted(sums.items()))
        current = folder
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    except BaseException as exc:  # no half-written clip left behind, whatever stopped it
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):  # a full disk, no permission: named with the file it happened to
            raise MediaError(f"{exc.filename or current}: cannot be written ({exc.strerror or exc})") from exc
        raise
    return sums


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as ``np.save`` writes a C-ordered one, as one ``bytes`` (:func:`npy_parts` joined)."""
    return b"".join(npy_parts(array))


def npy_parts(array: np.ndarray) -> list[bytes | memoryview]:
    """An array as ``np.save`` writes a C-ordered one (another order is written C-ordered: the same array loads), as
    its header and the array's own memory (no copy of a clip's 5 MB: the copies into and out of a BytesIO were a
    third of writing a clip), each written with ``write``, so a failure carries its errno (``np.save`` to a file
    name reports a full disk as "problem writing element N" without saying why)."""
    data = np.ascontiguousarray(array)
    if data.dtype.hasobject:
        raise ValueError("an array of Python objects has no .npy bytes without pickle")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(data))
    return [header.getvalue(), data.reshape(-1).view(np.uint8).data]


MAT_HEADER = b"MATLAB 5.0 MAT-file, written by nlos-rig (NLOS-Track real-shot clip)"


def mat_bytes(variables: dict[str, Any]) -> bytes:
    """MATLAB v5 file content (scipy.io.savemat, compressed) with a fixed header text.

    savemat writes its creation time into the 116-byte header text; the same clip must give the same bytes
    (datasets are compared by their checksums), so that text is replaced by a fixed one of the same length.
    """
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, do_compression=True)
    data = bytearray(buf.getvalue())
    data[:116] = MAT_HEADER.ljust(116, b" ")
    return bytes(data)


def read_clip(folder: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """Read a clip as the public NLOS-Track loader does -> (video (3, T, S, S) uint8, route.mat contents)."""
    folder = Path(folder)
    try:
        video = np.load(folder / "video_128.npy")
        mat = scipy.io.loadmat(folder / "route.mat")
    except (OSError, ValueError) as exc:
        raise MediaError(f"{folder}: not a readable clip ({exc})") from None
    return video, mat


def load_manifest(dataset: Path) -> dict[str, Any] | None:
    """The dataset's manifest.json, checked (:func:`check_manifest`), or None when there is none yet."""
    path = Path(dataset) / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ConfigError(path, "", f"not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, "", f"cannot be read as UTF-8 text ({exc})") from None
    check_manifest(path, data)
    return data


RUN_STATUSES = ("running", "complete", "partial", "interrupted")
_CLIP_ID = re.compile(r"[0-9]{1,9}")
_HEX64 = re.compile(r"[0-9a-f]{64}")


def is_file_name(name: Any) -> bool:
    """Whether ``name`` is a plain file name (no folder part, not '.' or '..', no NUL): safe to join to a folder."""
    return (isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\\" not in name
            and "\0" not in name)


def check_manifest(path: Path, data: Any) -> None:
    """Refuse a manifest whose ids, file names or fields could make a reader fail or a writer reach outside the
    dataset: ConfigError naming manifest.json and the field (``clips[3].sha256``), before anything is read or
    deleted. A manifest without ``takes`` (hand-made) gets an empty list."""
    if not isinstance(data, dict) or not isinstance(data.get("clips"), list):
        raise ConfigError(path, "clips", "expected a manifest with a list of clips")
    seen: dict[str, int] = {}
    for i, clip in enumerate(data["clips"]):
        where = f"clips[{i}]"
        if not isinstance(clip, dict):
            raise ConfigError(path, where, f"expected a mapping (id, split, session, take, sha256), got {clip!r:.60}")
        cid = clip.get("id")
        if not isinstance(cid, str) or not _CLIP_ID.fullmatch(cid):
            raise ConfigError(path, f"{where}.id", f"expected a clip number like '0000', got {cid!r:.60}")
        if cid in seen:
            raise ConfigError(path, f"{where}.id", f"{cid!r} is also the id of clips[{seen[cid]}]")
        seen[cid] = i
        if clip.get("split") not in ("train", "val", "test"):
            raise ConfigError(path, f"{where}.split", f"expected train, val or test, got {clip.get('split')!r:.60}")
        for key in ("session", "take"):
            if not isinstance(clip.get(key), str):
                raise ConfigError(path, f"{where}.{key}", f"expected a name, got {clip.get(key)!r:.60}")
        sums = clip.get("sha256")
        if not isinstance(sums, dict) or not sums:
            raise ConfigError(path, f"{where}.sha256", f"expected a mapping of file name -> SHA-256, got {sums!r:.60}")
        for name, digest in sums.items():
            if not is_file_name(name):
                raise ConfigError(path, f"{where}.sha256", f"{name!r:.60} is not a plain file name in the clip folder")
            if not isinstance(digest, str) or not _HEX64.fullmatch(digest):
                raise ConfigError(path, f"{where}.sha256.{name}", f"expected 64 hex digits, got {digest!r:.80}")
        sizes = clip.get("bytes")
        if sizes is not None and (not isinstance(sizes, dict) or set(sizes) != set(sums) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in sizes.values())):
            raise ConfigError(path, f"{where}.bytes", "expected a size in bytes for each file of sha256, got "
                                                      f"{sizes!r:.80}")
    takes = data.setdefault("takes", [])
    if not isinstance(takes, list):
        raise ConfigError(path, "takes", f"expected a list of takes, got {takes!r:.60}")
    for i, take in enumerate(takes):
        if not isinstance(take, dict) or not all(isinstance(take.get(k), str) for k in ("session", "take")):
            raise ConfigError(path, f"takes[{i}]", f"expected a mapping with a session and a take name, got "
                                                   f"{take!r:.60}")
    run = data.get("run")
    if run is not None:
        if not isinstance(run, dict) or run.get("status") not in RUN_STATUSES:
            raise ConfigError(path, "run.status", f"expected one of {', '.join(RUN_STATUSES)}, got "
                                                  f"{(run.get('status') if isinstance(run, dict) else run)!r:.60}")
        for key in ("asked", "failed", "excluded"):
            if not isinstance(run.get(key, []), list):
                raise ConfigError(path, f"run.{key}", f"expected a list, got {run.get(key)!r:.60}")


def write_manifest(dataset: Path, manifest: dict[str, Any]) -> None:
    atomic_write(Path(dataset) / MANIFEST, json.dumps(manifest, indent=1) + "\n")


# What a dataset folder holds (contracts.md), besides dot-named working folders (.lock, .staging, .work).
CARD = "README.md"
DATASET_ENTRIES = (MANIFEST, SUBSET, ALIAS, CARD, "reports")


def verify(dataset: Path, wait_s: float = 0.0) -> list[str]:
    """Check the dataset against its manifest -> problems (empty when all verify), under the dataset's shared lock.

    Every clip file against its SHA-256 (every byte, no cache); clip folders or files in real-shot/ the manifest
    does not list (a loader that lists folders would read them); a real_shot/ that is not an alias of real-shot/
    (a link to it, or a copy equal to the manifest: :func:`rig.package.alias.alias_problems`); entries of the
    dataset folder that are not part of it (:data:`DATASET_ENTRIES`); clips missing; no clips at all; and the
    last run: unfinished (killed, interrupted) or partial (takes failed).
    """
    dataset = Path(dataset)
    with lock.shared(dataset, wait_s=wait_s, hint="verify it when that run has ended (or --wait SECONDS)"):
        return _verify_unlocked(dataset)


def _verify_unlocked(dataset: Path) -> list[str]:
    manifest = load_manifest(dataset)
    if manifest is None:
        return [f"{dataset}: no {MANIFEST}"]
    problems = run_problems(dataset, manifest.get("run"))
    if not manifest["clips"]:
        problems.append(f"{dataset / MANIFEST}: lists no clips: an empty dataset")
    listed: dict[str, dict[str, Any]] = {c["id"]: c for c in manifest["clips"]}
    for clip in manifest["clips"]:
        folder = clip_folder(dataset, clip["id"])
        if not folder.is_dir():
            problems.append(f"{folder}: missing (the manifest lists clip {clip['id']} of {clip['session']}/"
                            f"{clip['take']})")
            continue
        for name, digest in clip["sha256"].items():
            path = folder / name
            if not path.is_file():
                problems.append(f"{path}: missing")
            elif hash_bytes_of(path) != digest:
                problems.append(f"{path}: checksum differs from the manifest")
        for extra in sorted(set(_names(folder)) - set(clip["sha256"])):
            problems.append(f"{folder / extra}: not in the manifest (a loader would find it in the clip folder)")
    clips_dir = dataset / SUBSET
    for extra in sorted(set(_names(clips_dir)) - set(listed)):
        problems.append(f"{clips_dir / extra}: not in the manifest (a loader listing {SUBSET}/ would read it)")
    problems += alias_problems(dataset, manifest["clips"], held_mode(manifest))
    for extra in sorted(n for n in set(_names(dataset)) - set(DATASET_ENTRIES) if not n.startswith(".")):
        problems.append(f"{dataset / extra}: not part of the dataset (it holds {', '.join(DATASET_ENTRIES)} and "
                        "dot-named working folders): move it out, or a copy of the dataset carries it along")
    return problems


def _names(folder: Path) -> list[str]:
    try:
        return [p.name for p in folder.iterdir()]
    except OSError:
        return []


def run_problems(dataset: Path, run: dict[str, Any] | None) -> list[str]:
    """What the manifest says about how the last ``rig process`` into ``dataset`` ended, as problems.

    Called under the dataset's lock: a run still "running" has no live writer, so it was killed.
    """
    if run is None:  # a dataset from before runs were recorded
        return []
    where = dataset / MANIFEST
    status = run["status"]
    since = f"started {run.get('started_at')} by pid {run.get('pid')} on {run.get('host')}"
    redo = "; run the same rig process command again to finish it"
    if status == "running":
        return [f"{where}: run: unfinished: the last rig process ({since}) ended without finishing (killed, or the "
                f"machine stopped){redo}"]
    if status == "interrupted":
        why = f" ({run['reason']})" if run.get("reason") else ""
        return [f"{where}: run: interrupted{why} at {run.get('ended_at')} ({since}){redo}"]
    if status == "partial":
        failed = [f"{f.get('take')} ({f.get('reason')})" if isinstance(f, dict) else str(f)
                  for f in run.get("failed", [])]
        return [f"{where}: run: partial: {len(failed)} take(s) failed: " + "; ".join(failed)]
    return []


def open_manifest(dataset: Path, plain: dict[str, Any], force: bool) -> dict[str, Any]:
    """The dataset's manifest for a run with settings ``plain`` (a new one when there is none).

    Other settings are refused, naming only those that differ, unless ``force``, which deletes the clips and
    starts afresh; the same settings in an older form are accepted as they are (and never wiped).
    """
    manifest = load_manifest(dataset)
    if manifest is not None:
        held = normalize_config(manifest.get("config"))
        if held != plain:
            changed = differences(held, plain)
            if not force:
                raise ConfigError(dataset / MANIFEST, "config",
                                  "the dataset holds clips made with other settings (" + "; ".join(changed)
                                  + "): write to another folder, or --force to start it afresh")
            log.warning("--force: starting %s afresh (%s)", dataset, "; ".join(changed))
            remove_clips(dataset, manifest["clips"])
            (dataset / MANIFEST).unlink()
            manifest = None
        elif manifest.get("config") != plain:  # an older (flat) form of the same settings: written in today's form
            manifest["config"] = plain
            write_manifest(dataset, manifest)
    if manifest is None:
        manifest = {"format": "NLOS-Track real-shot", "software": {"nlos-rig": package_version()}, "config": plain,
                    "clips": [], "takes": []}
    return manifest


def clip_folder(dataset: Path, clip_id: Any) -> Path:
    """A manifest's clip id -> its folder, refusing any id that is not a plain clip number inside the dataset."""
    if not isinstance(clip_id, str) or not _CLIP_ID.fullmatch(clip_id):
        raise ConfigError(Path(dataset) / MANIFEST, "clips.id", f"expected a clip number like '0000', got {clip_id!r}")
    return Path(dataset) / SUBSET / clip_id


def remove_clips(dataset: Path, clips: list[dict[str, Any]]) -> None:
    """Delete these clips' folders: every id is checked before the first folder goes."""
    for folder in [clip_folder(dataset, c.get("id") if isinstance(c, dict) else c) for c in clips]:
        shutil.rmtree(folder, ignore_errors=True)


def kept_prefix(dataset: Path, manifest: dict[str, Any], wanted: list[tuple[str, str, str]], *,
                rehash: bool = False) -> int:
    """How many of the manifest's takes are the first of ``wanted`` (session, take, digest), unchanged and with
    every clip file in place (:func:`clip_intact`: sizes, or every byte with ``rehash``); a run killed while
    moving clips in leaves some out, a truncated or replaced file has another size."""
    n = 0
    for entry, (session, take, digest) in zip(manifest["takes"], wanted, strict=False):
        if (entry.get("session"), entry.get("take"), entry.get("provenance")) != (session, take, digest):
            break
        clips = [c for c in manifest["clips"] if (c.get("session"), c.get("take")) == (session, take)]
        if not all(clip_intact(dataset, c, rehash=rehash) for c in clips):
            log.warning("%s/%s: clip files missing or changed in %s: packaging it again", session, take, dataset)
            break
        n += 1
    return n


def clip_intact(dataset: Path, clip: dict[str, Any], *, rehash: bool = False) -> bool:
    """Whether every file of a (checked) manifest clip is in place as the manifest says.

    Cheap by default: each file's size against ``bytes`` (a truncated or replaced file; a same-size change is
    found by ``rehash``, which reads every byte, not trusting nlos_core.digest's memory: on NFS a client's
    attribute cache can show a stale stat). A clip from before ``bytes`` was recorded is hashed once (through
    that memory, as before) and gets its ``bytes``.
    """
    folder = clip_folder(dataset, clip.get("id"))
    sums: dict[str, str] = clip["sha256"]
    sizes: dict[str, int] | None = clip.get("bytes")
    for name, digest in sums.items():
        path = folder / name
        try:
            size = path.stat().st_size if path.is_file() else -1
        except OSError:
            size = -1
        if size < 0 or (sizes is not None and size != sizes[name]):
            return False
        try:
            if rehash and hash_bytes_of(path) != digest:
                return False
            if not rehash and sizes is None and file_digest(path) != f"sha256:{digest}":
                return False
        except MediaError:
            return False
    if sizes is None:
        clip["bytes"] = {name: (folder / name).stat().st_size for name in sums}
    return True


def drop_takes_after(dataset: Path, manifest: dict[str, Any], kept: int) -> None:
    """Forget (and delete the clips of) every take after the first ``kept``: they are packaged again, in order."""
    keep = {(t["session"], t["take"]) for t in manifest["takes"][:kept]}
    dropped = [c for c in manifest["clips"] if (c.get("session"), c.get("take")) not in keep]
    if not dropped and len(manifest["takes"]) == kept:
        return
    remove_clips(dataset, dropped)
    redo = [f"{t['session']}/{t['take']}" for t in manifest["takes"][kept:]]
    if redo:
        log.warning("packaging again (changed, or after a changed take): %s", ", ".join(redo))
    manifest["clips"] = [c for c in manifest["clips"] if (c.get("session"), c.get("take")) in keep]
    manifest["takes"] = manifest["takes"][:kept]
    refresh_manifest(manifest)
    write_manifest(dataset, manifest)


def refresh_manifest(manifest: dict[str, Any]) -> None:
    manifest["updated_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    manifest["splits"] = {s: [c["id"] for c in manifest["clips"] if c["split"] == s] for s in ("train", "val", "test")}


def next_clip_id(manifest: dict[str, Any]) -> int:
    return 1 + max((int(c["id"]) for c in manifest["clips"]), default=-1)


_FLAT_CLEAN_KEYS = ("max_fill", "max_speed_m_s", "max_height_dev_m")


def normalize_config(plain: Any) -> Any:
    """A dataset manifest's ``config`` in today's form: the flat cleaning keys of datasets written before
    ``clean`` was nested are moved into ``clean`` (the same settings, so such a dataset is not refused)."""
    if not isinstance(plain, dict) or "clean" in plain or not any(k in plain for k in _FLAT_CLEAN_KEYS):
        return plain
    out = {k: v for k, v in plain.items() if k not in _FLAT_CLEAN_KEYS}
    out["clean"] = {k: plain[k] for k in _FLAT_CLEAN_KEYS if k in plain}
    out["clean"].setdefault("fill", "linear")  # added later: the straight line was the only fill of that time
    return out
