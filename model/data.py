"""Reading the packaged dataset (NLOS-Track layout) for training: clips, splits, random windows.

Layout (contracts.md "Packaged dataset")::

    DATASET/manifest.json                       clips[i]: id, split (train/val/test, per take), session, take
    DATASET/real-shot/NNNN/video_128.npy        uint8 (3, T, 128, 128), RGB, channels then time
    DATASET/real-shot/NNNN/route.mat            route (T, 2) = x / W, y / D; map_size [W, D] in metres

Splits (:func:`splits`) never draw clips at random: they come from a split file the user names, else from
the manifest's per-take split (``rig process``), else -- for a public download without our manifest -- from
contiguous ranges of the sorted clip folders (first 80 % train, next 10 % val, last 10 % test), so that
neighbouring clips, which come from the same recording, mostly stay on one side. Every process and every run
computes the same lists.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io
import torch
from torch.utils.data import Dataset

from model.errors import ModelFileNotFoundError, ModelInputError
from nlos_core import lock
from nlos_core.config import read_yaml
from nlos_core.errors import FormatError

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
VIDEO_FILE = "video_128.npy"
ROUTE_FILE = "route.mat"


@dataclass(frozen=True)
class Clip:
    """One clip: video (3, T, H, W) uint8 RGB, route (T, 2) float32 in route units, map_size (2,) [W, D] m."""

    video: np.ndarray
    route: np.ndarray
    map_size: np.ndarray

    @property
    def frames(self) -> int:
        return int(self.route.shape[0])


def load_route(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Clip folder -> route (T, 2) float32 and map_size (2,) float64 from its route.mat (keys checked)."""
    path = Path(folder) / ROUTE_FILE
    if not path.is_file():
        raise ModelFileNotFoundError(f"{path}: route file not found")
    try:
        mat = scipy.io.loadmat(str(path))
    except Exception as exc:  # scipy raises several types for a file that is not MATLAB v5
        raise ModelInputError(f"{path}: not a readable MATLAB file ({exc})") from None
    for key in ("route", "map_size"):
        if key not in mat:
            raise ModelInputError(f"{path}: key {key!r} is missing (keys: {', '.join(k for k in mat if k[0] != '_')})")
    route = np.asarray(mat["route"], dtype=np.float64)
    if route.ndim != 2 or route.shape[1] != 2 or route.shape[0] < 1:
        raise ModelInputError(f"{path}: key 'route': expected shape (T, 2), got {route.shape}")
    if not np.all(np.isfinite(route)):
        raise ModelInputError(f"{path}: key 'route': contains NaN or infinite values")
    map_size = np.asarray(mat["map_size"], dtype=np.float64).reshape(-1)
    if map_size.shape != (2,) or not np.all(np.isfinite(map_size)) or np.any(map_size <= 0):
        raise ModelInputError(f"{path}: key 'map_size': expected two sizes [W, D] > 0 in metres, "
                              f"got {np.asarray(mat['map_size']).tolist()}")
    return route.astype(np.float32), map_size


def _open_video(path: Path, frames: int | None, mmap: bool) -> np.ndarray:
    if not path.is_file():
        raise ModelFileNotFoundError(f"{path}: video file not found")
    try:
        video = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ModelInputError(f"{path}: not a readable .npy array ({exc})") from None
    if video.dtype != np.uint8 or video.ndim != 4 or video.shape[0] != 3:
        raise ModelInputError(f"{path}: expected uint8 of shape (3, T, H, W), got {video.dtype} {video.shape}")
    if frames is not None and video.shape[1] != frames:
        raise ModelInputError(f"{path}: {video.shape[1]} frames but route.mat has {frames} positions")
    return video


def load_clip(folder: Path, video_file: str = VIDEO_FILE, mmap: bool = False) -> Clip:
    """Clip folder -> :class:`Clip` (video (3, T, H, W) uint8, route (T, 2) float32, map_size (2,)); checks shapes."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ModelFileNotFoundError(f"{folder}: clip folder not found")
    route, map_size = load_route(folder)
    video = _open_video(folder / video_file, route.shape[0], mmap)
    return Clip(video, route, map_size)


def _sorted_ids(ids: Sequence[str]) -> list[str]:
    return sorted(ids, key=lambda s: (0, int(s), s) if s.isdigit() else (1, 0, s))


def _expand(entries: Any, path: Path, split: str) -> list[str]:
    if not isinstance(entries, list):
        raise ModelInputError(f"{path}: {split}: expected a list of clip ids or 'first-last' ranges")
    out: list[str] = []
    for item in entries:
        text = str(item)
        m = re.fullmatch(r"(\d+)-(\d+)", text)
        if m:
            a, b = m.groups()
            if int(b) < int(a):
                raise ModelInputError(f"{path}: {split}: range {text!r} ends before it starts")
            out += [f"{i:0{len(a)}d}" for i in range(int(a), int(b) + 1)]
        else:
            out.append(text)
    return out


def _read_split_file(path: Path) -> dict[str, list[str]]:
    path = Path(path)
    if not path.is_file():
        raise ModelFileNotFoundError(f"{path}: split file not found")
    if path.suffix != ".json":
        try:
            data = read_yaml(path)  # the project's one YAML loader: refuses aliases, duplicate keys, > 1 MiB
        except FormatError as exc:  # a ModelInputError (a ValueError) for callers of the model package
            raise ModelInputError(str(exc)) from None
    else:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ModelInputError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, Mapping):
        raise ModelInputError(f"{path}: expected a mapping {{train: [...], val: [...], test: [...]}}")
    unknown = sorted(set(map(str, data)) - set(SPLITS))
    if unknown:
        raise ModelInputError(f"{path}: {unknown[0]}: unknown split (expected train, val, test)")
    return {s: _expand(data.get(s) or [], path, s) for s in SPLITS}


def _check_id(cid: Any, source: Path, where: str) -> str:
    """A clip id from a manifest or split file -> itself, if it names a folder inside the subset (no '/', '..')."""
    if not isinstance(cid, str) or cid in ("", ".", "..") or any(c in cid for c in "/\\\0"):
        raise ModelInputError(f"{source}: {where}: expected a clip folder name like '0003', got {cid!r:.60}")
    return cid


def _run_warning(root: Path, manifest: Mapping[str, Any]) -> None:
    """Say when the last ``rig process`` run into this dataset did not end well (``rig verify`` says what)."""
    run = manifest.get("run")
    status = run.get("status") if isinstance(run, Mapping) else None
    if status in ("running", "interrupted"):
        log.warning("%s: the last rig process run into it did not finish (%s): some clips may be missing; "
                    "`rig verify %s` says what", root, status, root)
    elif status == "partial":
        log.warning("%s: the last rig process run into it had takes that failed: `rig verify %s` lists them",
                    root, root)


def splits(root: Path, split_file: Path | None = None, subset: str = "real-shot", *, wait_s: float = 0.0
           ) -> dict[str, list[str]]:
    """Dataset folder -> ``{"train": [clip ids], "val": [...], "test": [...]}``, the same on every process.

    From ``split_file`` if given, else DATASET/manifest.json (each clip's ``split``), else contiguous ranges of
    the sorted clip folders under ``subset`` (80 % / 10 % / 10 %). Ids are clip folder names, e.g. ``"0003"``.
    Read under the dataset's shared lock (nlos_core.lock): refused while ``rig process`` writes it, unless that
    ends within ``wait_s``.
    """
    with lock.shared(Path(root), wait_s=wait_s, hint="open it when that run has ended (or --wait SECONDS)"):
        return _splits(Path(root), split_file, subset)


# The two names of the real-shot clips (contracts.md): ours and the authors' loader's (a link or a copy).
SUBSET_NAMES = ("real-shot", "real_shot")


def clips_folder(root: Path, subset: str = "real-shot") -> Path:
    """The folder of ``subset``'s clip folders: ``root/subset``, or where only the other name of the real-shot clips
    is there (a download laid out for the authors' code holds ``real_shot/`` alone), that one."""
    folder = Path(root) / subset
    if not folder.is_dir() and subset in SUBSET_NAMES:
        other = Path(root) / SUBSET_NAMES[1 - SUBSET_NAMES.index(subset)]
        if other.is_dir():
            return other
    return folder


def _splits(root: Path, split_file: Path | None, subset: str) -> dict[str, list[str]]:
    clips_dir = clips_folder(root, subset)
    if not clips_dir.is_dir():
        raise ModelFileNotFoundError(f"{clips_dir}: no clip folder (expected DATASET/{subset}/NNNN/)")
    present = {p.name for p in clips_dir.iterdir() if p.is_dir() and not p.name.startswith(".")}
    if split_file is not None:
        source: Path = Path(split_file)
        out = _read_split_file(source)
    elif (root / MANIFEST).is_file():
        source = root / MANIFEST
        try:
            manifest = json.loads(source.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ModelInputError(f"{source}: not valid JSON: {exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ModelInputError(f"{source}: cannot be read as UTF-8 text ({exc})") from None
        clips = manifest.get("clips") if isinstance(manifest, dict) else None
        if not isinstance(clips, list):
            raise ModelInputError(f"{source}: key 'clips': expected a list of clips")
        _run_warning(root, manifest)
        out = {s: [] for s in SPLITS}
        for i, clip in enumerate(clips):
            if not isinstance(clip, dict) or "id" not in clip or "split" not in clip:
                raise ModelInputError(f"{source}: clips[{i}]: expected a mapping with 'id' and 'split'")
            if clip["split"] not in SPLITS:
                raise ModelInputError(f"{source}: clips[{i}].split: expected train, val or test, got {clip['split']!r}")
            out[clip["split"]].append(_check_id(clip["id"], source, f"clips[{i}].id"))
    else:
        ids = _sorted_ids(list(present))
        if not ids:
            raise ModelInputError(f"{clips_dir}: no clip folders")
        n_val, n_test = round(0.1 * len(ids)), round(0.1 * len(ids))
        n_train = len(ids) - n_val - n_test
        log.warning("%s has no %s: splitting its %d clips by folder order (first %d train, next %d val, "
                    "last %d test); give a split file to choose", root, MANIFEST, len(ids), n_train, n_val, n_test)
        return {"train": ids[:n_train], "val": ids[n_train:n_train + n_val], "test": ids[n_train + n_val:]}
    seen: dict[str, str] = {}
    for split in SPLITS:
        for cid in out[split]:
            _check_id(cid, source, split)
            if cid in seen:
                raise ModelInputError(f"{source}: clip {cid} is in both {seen[cid]} and {split}")
            seen[cid] = split
            if cid not in present:
                raise ModelFileNotFoundError(f"{source}: {split} clip {cid} has no folder {clips_dir / cid}")
    return {s: _sorted_ids(out[s]) for s in SPLITS}


def to_frames(video: np.ndarray, image_size: int | None = None) -> torch.Tensor:
    """(3, T, H, W) uint8 -> (T, 3, S, S) float32 in [0, 1] (area-resized when ``image_size`` S is given)."""
    x = torch.from_numpy(np.array(video)).permute(1, 0, 2, 3).float().div_(255.0)
    if image_size is not None and tuple(x.shape[-2:]) != (image_size, image_size):
        x = torch.nn.functional.interpolate(x, size=(image_size, image_size), mode="area")
    return x.contiguous()


class ClipWindows(Dataset):
    """Windows of T' frames, one per clip per step: item -> ((T', 3, S, S) float32 in [0, 1], (T', 2) route).

    With ``random=True`` (training) the window start of clip i in epoch e is drawn from a generator seeded
    with (seed, e, i): the same windows whatever the worker, process or batch layout, different each epoch.
    With ``random=False`` (validation) every window starts at frame 0. ``windows_per_clip`` > 1 draws several
    windows of each clip per epoch (items k * clips + i belong to clip i), for datasets of few long clips.
    An item key is an index (using the epoch of :meth:`set_epoch`) or an ``(epoch, index)`` pair, which keeps
    persistent workers in step.
    """

    def __init__(self, root: Path, split: str | None = "train", window: int = 128, image_size: int | None = None,
                 *, clip_ids: Sequence[str] | None = None, seed: int = 0, random: bool = True,
                 subset: str = "real-shot", video_file: str = VIDEO_FILE, split_file: Path | None = None,
                 windows_per_clip: int = 1, wait_s: float = 0.0) -> None:
        self.root = Path(root)
        # Opened under the dataset's shared lock: never while rig process moves clips in (see :func:`splits`).
        with lock.shared(self.root, wait_s=wait_s, hint="open it when that run has ended (or --wait SECONDS)"):
            self._open(split, clip_ids, window, image_size, seed, random, subset, video_file, split_file,
                       windows_per_clip)

    def _open(self, split: str | None, clip_ids: Sequence[str] | None, window: int, image_size: int | None,
              seed: int, random: bool, subset: str, video_file: str, split_file: Path | None,
              windows_per_clip: int) -> None:
        if clip_ids is None:
            if split not in SPLITS:
                raise ModelInputError(f"split: expected train, val or test, got {split!r}")
            clip_ids = _splits(self.root, split_file, subset)[split]
        self.clip_ids = list(clip_ids)
        self.window, self.image_size, self.seed, self.random = int(window), image_size, int(seed), bool(random)
        self.video_file = video_file
        self.windows_per_clip = int(windows_per_clip)
        if self.windows_per_clip < 1:
            raise ModelInputError(f"windows_per_clip: expected an integer >= 1, got {windows_per_clip}")
        self.epoch = 0
        self.folders = [clips_folder(self.root, subset) / cid for cid in self.clip_ids]
        self.routes: list[np.ndarray] = []
        self.map_sizes: list[np.ndarray] = []
        for folder in self.folders:
            if not folder.is_dir():
                raise ModelFileNotFoundError(f"{folder}: clip folder not found")
            route, map_size = load_route(folder)
            video = _open_video(folder / video_file, route.shape[0], mmap=True)
            if video.shape[1] < self.window:
                raise ModelInputError(f"{folder}: {video.shape[1]} frames, fewer than the window of {self.window} "
                                      "frames (data.window / --window)")
            self.routes.append(route)
            self.map_sizes.append(map_size)

    def __len__(self) -> int:
        return len(self.clip_ids) * self.windows_per_clip

    def clip_index(self, index: int) -> int:
        """Item ``index`` -> the index of its clip (items k * clips + i are windows of clip i)."""
        return int(index) % len(self.clip_ids)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def start(self, index: int, epoch: int | None = None) -> int:
        """First frame of item ``index``'s window in ``epoch`` (default: the current one)."""
        if not self.random:
            return 0
        e = self.epoch if epoch is None else int(epoch)
        T = self.routes[self.clip_index(index)].shape[0]
        return int(np.random.default_rng([self.seed, e, index]).integers(0, T - self.window + 1))

    def __getitem__(self, key: int | tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        epoch, index = (key if isinstance(key, tuple) else (None, key))
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"item {index} of {len(self)}")
        s, c = self.start(index, epoch), self.clip_index(index)
        video = np.load(self.folders[c] / self.video_file, mmap_mode="r")
        frames = to_frames(video[:, s:s + self.window], self.image_size)
        route = torch.from_numpy(self.routes[c][s:s + self.window].copy())
        return frames, route
