"""What the authors' code (AgainstEntropy/NLOS-Track) expects of a dataset, and ``rig export --for authors-code``.

Facts from their public code (read, not copied; file names are theirs):

- ``data/dataset.py``: ``TrackingDataset(data_type='real_shot')`` lists ``sorted(os.listdir(ROOT/real_shot))``,
  loads ``video_128.npy`` and slices ``video[:, s:s+L]`` with ``s = random.randint(0, 250 - L)`` (250: its
  fixed real-shot length), ``route.mat['route'][s:s+L]`` and ``map_size`` (1, 2); the video reaches the model in
  its stored dtype. ``split_dataset`` gives ``int(N * 0.8)`` clips to training and the rest to validation
  (``random_split``, every clip, at random); ``utils/trainer.py`` batches training with ``drop_last=True``
  (``train.py``: ``-b`` 32, ``configs/default.yaml``: ``route_len`` 128).
- ``models.py``: PAC-Net and P-Net take frame differences *before* converting to float
  (``torch.sub(I[:, :, 1:], I[:, :, :-1]).float()``). On uint8 clips (ours, as contracts.md fixes) a negative
  difference wraps to 256 - d; the raw frames go in as floats in [0, 255].

So our datasets load unchanged (through ``real_shot/``), but their P-encoder sees wrapped differences. The export
writes the same clips with a signed video dtype (int16 by default: exact differences in [-255, 255], frames still
[0, 255]) and links the files that do not change; the dataset itself is not touched.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core import lock
from nlos_core.atomic import atomic_write
from nlos_core.digest import hash_bytes_of
from nlos_core.errors import MediaError, UserError
from nlos_core.version import package_version
from rig.package.alias import ALIAS, SUBSET
from rig.package.dataset import clip_folder, load_manifest, npy_bytes

log = logging.getLogger(__name__)

AUTHORS_SUBSET = ALIAS  # the folder their TrackingDataset opens (their README names real-shot/)
AUTHORS_FRAMES = 250  # their TrackingDataset's fixed length of a real-shot clip
AUTHORS_TRAIN_RATIO = 0.8  # configs/default.yaml train_ratio; int(N * ratio) clips train, the rest validate
AUTHORS_BATCH = 32  # train.py's -b default; training batches drop the last incomplete one
AUTHORS_WINDOW = 128  # configs/default.yaml route_len
EXPORT_DTYPES = ("int16", "float32")
EXPORT_RECORD = "export.json"
VIDEO = "video_128.npy"
ROUTE = "route.mat"


def authors_split(clips: int, train_ratio: float = AUTHORS_TRAIN_RATIO) -> tuple[int, int]:
    """Clip count -> (training clips, validation clips) as their ``split_dataset`` draws them."""
    train = int(clips * train_ratio)
    return train, clips - train


def authors_train_batches(clips: int, batch: int = AUTHORS_BATCH) -> int:
    """Training batches per epoch their trainer gets from ``clips`` clips (``drop_last=True``)."""
    return authors_split(clips)[0] // batch


def min_clips_for_authors(batch: int = AUTHORS_BATCH) -> int:
    """The fewest clips that give their trainer one training batch of ``batch``."""
    n = batch
    while authors_train_batches(n, batch) < 1:
        n += 1
    return n


def small_dataset_warnings(dataset: Path, manifest: dict[str, Any]) -> list[str]:
    """Why a dataset is too small (or too short) for a split, ours or the authors' -> one line each ([] if none)."""
    clips = manifest.get("clips", [])
    n = len(clips)
    out = []
    counts = {s: sum(1 for c in clips if c.get("split") == s) for s in ("train", "val", "test")}
    empty = [s for s, k in counts.items() if k == 0]
    if n and empty:
        takes = len(manifest.get("takes", []))
        out.append(f"{dataset}: our splits (drawn per take) hold train {counts['train']}, val {counts['val']}, "
                   f"test {counts['test']} clip(s) from {takes} take(s): {', '.join(empty)} empty; add takes (each "
                   "take goes whole to one split) or give rig train a split file")
    train, _val = authors_split(n)
    batches = authors_train_batches(n)
    if n and batches == 0:
        out.append(f"{dataset}: the authors' trainer would get {train} training clip(s) and 0 training batches "
                   f"from {n} clip(s) (int({n} x {AUTHORS_TRAIN_RATIO}) clips, batches of {AUTHORS_BATCH} dropping "
                   f"the last): it needs at least {min_clips_for_authors()} clips")
    short = sorted({int(c["frames"]) for c in clips if isinstance(c.get("frames"), int)
                    and c["frames"] < AUTHORS_FRAMES})
    if short:
        out.append(f"{dataset}: clips of {', '.join(map(str, short))} frames: the authors' loader assumes "
                   f"{AUTHORS_FRAMES} (it draws windows up to frame {AUTHORS_FRAMES}): --clip-frames "
                   f"{AUTHORS_FRAMES} for their code")
    return out


@dataclass(frozen=True)
class ExportSummary:
    out: Path
    clips: int
    dtype: str
    linked: int
    copied: int
    notes: list[str]

    def format(self) -> str:
        how = f"{self.linked} file(s) linked" + (f", {self.copied} copied (another filesystem)" if self.copied else "")
        lines = [f"{self.out}: {self.clips} clip(s) for the authors' code, videos as {self.dtype} in "
                 f"{AUTHORS_SUBSET}/ ({how}); record in {self.out / EXPORT_RECORD}"]
        return "\n".join(lines + self.notes)


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_export_target(dataset: Path, out: Path) -> None:
    """Refuse an OUT inside (or equal to) DATASET, or an OUT that exists and is not empty (UserError, one line)."""
    d, o = Path(dataset).resolve(), Path(out).resolve()
    if _inside(o, d):
        raise UserError(f"{out}: inside the dataset {dataset} (it would become part of what it is made from): "
                        "choose a folder outside it")
    if Path(out).is_symlink() or (Path(out).exists() and not Path(out).is_dir()):
        raise UserError(f"{out}: exists and is not a folder: choose a new folder")
    if Path(out).is_dir() and any(Path(out).iterdir()):
        raise UserError(f"{out}: exists and is not empty: choose a new folder (rig export writes only into an empty "
                        "or new one, and never deletes)")


def _link_or_copy(src: Path, dst: Path) -> bool:
    """A hard link where the filesystem allows it (the same bytes, no space), else a copy -> linked."""
    try:
        os.link(src, dst)
        return True
    except OSError:
        shutil.copy2(src, dst)
        return False


def export_for_authors(dataset: Path, out: Path, *, dtype: str = "int16", splits: tuple[str, ...] | None = None,
                       wait_s: float = 0.0) -> ExportSummary:
    """Write the dataset's clips as the authors' code trains on them correctly -> what was written.

    ``OUT/real_shot/NNNN/{video_128.npy (dtype), route.mat (a link)}``, ``OUT/real-shot`` a link to it, and
    ``OUT/export.json``. Built in ``OUT/.export.partial`` and moved in whole; read under DATASET's shared lock;
    nothing in DATASET changes. ``splits`` keeps only those of our splits (their trainer draws its own 80/20 split
    from every clip it finds, so ``("train", "val")`` keeps our test clips unseen).
    """
    dataset, out = Path(dataset), Path(out)
    if dtype not in EXPORT_DTYPES:
        raise UserError(f"--dtype: expected one of {', '.join(EXPORT_DTYPES)}, got {dtype!r}")
    check_export_target(dataset, out)
    with lock.shared(dataset, wait_s=wait_s, hint="export it when that run has ended (or --wait SECONDS)"):
        manifest = load_manifest(dataset)
        if manifest is None:
            raise UserError(f"{dataset}: no manifest.json (expected a dataset written by rig process)")
        status = (manifest.get("run") or {}).get("status")
        if status in ("running", "interrupted"):
            log.warning("%s: the last rig process run into it did not finish (%s): some clips may be missing; "
                        "`rig verify %s` says what", dataset, status, dataset)
        clips = [c for c in manifest["clips"] if splits is None or c["split"] in splits]
        if not clips:
            raise UserError(f"{dataset / 'manifest.json'}: no clips" + (f" in {', '.join(splits)}" if splits else ""))
        made = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        work = out / ".export.partial"
        try:
            summary = _write_export(dataset, out, work, manifest, clips, dtype)
        except BaseException:  # a full disk, Ctrl-C: nothing that looks like an export is left
            shutil.rmtree(work, ignore_errors=True)
            if made:
                shutil.rmtree(out, ignore_errors=True)
            raise
    return summary


def _write_export(dataset: Path, out: Path, work: Path, manifest: dict[str, Any], clips: list[dict[str, Any]],
                  dtype: str) -> ExportSummary:
    clips_dir = work / AUTHORS_SUBSET
    clips_dir.mkdir(parents=True)
    linked = copied = 0
    notes: list[str] = []
    record = []
    for clip in clips:
        src = clip_folder(dataset, clip["id"])
        dst = clips_dir / clip["id"]
        dst.mkdir()
        for name in (VIDEO, ROUTE):  # what goes out is what the manifest vouches for
            if clip["sha256"].get(name) != hash_bytes_of(src / name):
                raise MediaError(f"{src / name}: differs from the manifest's checksum (or is not listed): "
                                 f"`rig verify {dataset}` says what changed; `rig process` packages it again")
        try:
            video = np.load(src / VIDEO, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise MediaError(f"{src / VIDEO}: not a readable clip video ({exc})") from None
        if video.dtype != np.uint8 or video.ndim != 4 or video.shape[0] != 3:
            raise MediaError(f"{src / VIDEO}: expected uint8 (3, T, 128, 128) as rig process writes it, got "
                             f"{video.dtype} {video.shape}")
        frames = int(video.shape[1])
        if frames < AUTHORS_FRAMES:
            raise UserError(f"{src / VIDEO}: {frames} frames: the authors' loader draws windows up to frame "
                            f"{AUTHORS_FRAMES} of every real_shot clip (shorter ones give short windows that "
                            f"break its batches): make the dataset with --clip-frames {AUTHORS_FRAMES}")
        (dst / VIDEO).write_bytes(npy_bytes(np.asarray(video).astype(dtype)))
        if _link_or_copy(src / ROUTE, dst / ROUTE):
            linked += 1
        else:
            copied += 1
        record.append({"id": clip["id"], "split": clip["split"], "session": clip["session"], "take": clip["take"],
                       "frames": frames, "sha256": {n: hash_bytes_of(dst / n) for n in (ROUTE, VIDEO)}})
    longer = sorted({r["frames"] for r in record if r["frames"] > AUTHORS_FRAMES})
    if longer:
        notes.append(f"note: clips of {', '.join(map(str, longer))} frames: the authors' loader reads only the first "
                     f"{AUTHORS_FRAMES}")
    n = len(record)
    if authors_train_batches(n) == 0:
        notes.append(f"note: {n} clip(s) give the authors' trainer {authors_split(n)[0]} training clip(s), 0 batches "
                     f"of {AUTHORS_BATCH}: it needs at least {min_clips_for_authors()} clips")
    replace = out / AUTHORS_SUBSET
    os.replace(clips_dir, replace)
    shutil.rmtree(work, ignore_errors=True)
    try:
        os.symlink(AUTHORS_SUBSET, out / SUBSET, target_is_directory=True)  # the name their README gives
    except OSError as exc:
        notes.append(f"note: {out / SUBSET}: no link to {AUTHORS_SUBSET}/ ({exc.strerror or exc}); their code opens "
                     f"{AUTHORS_SUBSET}/ only")
    atomic_write(out / EXPORT_RECORD, json.dumps({
        "format": "NLOS-Track real-shot, for the authors' code (AgainstEntropy/NLOS-Track)",
        "software": {"nlos-rig": package_version()}, "source": str(dataset.resolve()),
        "source_manifest_sha256": hash_bytes_of(dataset / "manifest.json"), "video_dtype": dtype,
        "why": "their PAC-Net and P-Net subtract frames in the stored dtype: uint8 differences wrap, signed ones do "
               "not", "clips": record}, indent=1) + "\n")
    return ExportSummary(out, n, dtype, linked, copied, notes)
