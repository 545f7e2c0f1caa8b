"""The dataset card ``DATASET/README.md``: what the dataset holds and how to load it, from its manifest alone.

Written by ``rig process`` (atomically) at the end of every run, so it always describes the clips in place; edits
to it are overwritten. What it cannot know from the clips it takes from each take's ``recording`` entry
(:func:`take_facts`: subject, outfit, frame rates, crop), which ``rig process`` records as it packages a take.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from nlos_core.atomic import atomic_write
from rig.package.dataset import CARD, load_manifest
from rig.package.export import (
    AUTHORS_BATCH,
    AUTHORS_FRAMES,
    AUTHORS_SUBSET,
    AUTHORS_TRAIN_RATIO,
    AUTHORS_WINDOW,
    authors_split,
    authors_train_batches,
    min_clips_for_authors,
    small_dataset_warnings,
)
from rig.session.manifest import Session

SPLITS = ("train", "val", "test")


def take_facts(sess: Session, take: str) -> dict[str, Any]:
    """A take's recording facts for the card -> {subject, outfit, wall_fps, ceiling_fps, crop, room_size_m}."""
    t = sess.take(take)
    crop = sess.cameras.wall.crop
    crop_plain: dict[str, Any] | None = None
    if crop is not None and crop.square_px is not None:
        crop_plain = {"square_px": list(crop.square_px)}
    elif crop is not None and crop.quad_px is not None:
        crop_plain = {"quad_px": [list(p) for p in crop.quad_px]}
    return {"subject": t.subject or sess.subject or "", "outfit": t.outfit or sess.outfit or "",
            "wall_fps": sess.cameras.wall.fps, "ceiling_fps": sess.cameras.ceiling.fps,
            "wall_resolution": list(sess.cameras.wall.resolution), "crop": crop_plain,
            "room_size_m": list(sess.room_size_m)}


def _crop_text(rec: dict[str, Any]) -> str:
    crop = rec.get("crop")
    res = rec.get("wall_resolution")
    if isinstance(crop, dict) and "square_px" in crop:
        x, y, s = crop["square_px"]
        return f"square {s} px at ({x}, {y})"
    if isinstance(crop, dict) and "quad_px" in crop:
        return "quadrilateral " + " ".join(f"({p[0]:g}, {p[1]:g})" for p in crop["quad_px"])
    if isinstance(res, list) and len(res) == 2:
        return f"centre square of {min(res)} px (default)"
    return "not recorded"


def _fmt(value: Any, fmt: str = "g") -> str:
    return format(value, fmt) if isinstance(value, (int, float)) else "not recorded"


def _label_accuracy(clips: list[dict[str, Any]]) -> list[str]:
    """The clips' error budget (``label_error_mm``: rms, p95, sources) summarised, or "not measured"."""
    budgets = [c["label_error_mm"] for c in clips if isinstance(c.get("label_error_mm"), dict)
               and isinstance(c["label_error_mm"].get("rms"), (int, float))]
    lines = []
    if not budgets:
        lines.append("- Position error of the labels: **not measured** (no clip records an error budget, "
                     "`label_error_mm`).")
    else:
        rms = [float(b["rms"]) for b in budgets]
        p95 = [float(b["p95"]) for b in budgets if isinstance(b.get("p95"), (int, float))]
        lines.append(f"- Position error of the labels (error budget, {len(budgets)} of {len(clips)} clips): RMS "
                     f"median {statistics.median(rms):.1f} mm (range {min(rms):.1f} to {max(rms):.1f} mm)"
                     + (f", 95th percentile up to {max(p95):.1f} mm" if p95 else "") + ".")
        sources: dict[str, list[float]] = {}
        for b in budgets:
            for name, value in (b.get("sources") or {}).items():
                if isinstance(value, (int, float)):
                    sources.setdefault(str(name), []).append(float(value))
        if sources:
            lines.append("  By source (median RMS): " + ", ".join(
                f"{n} {statistics.median(v):.1f} mm" for n, v in sorted(sources.items(), key=lambda kv: -max(kv[1]))))
    interp = [int(c["interpolated_frames"]) for c in clips if isinstance(c.get("interpolated_frames"), int)]
    frames = sum(int(c.get("frames", 0)) for c in clips if isinstance(c.get("frames"), int))
    if interp and frames:
        lines.append(f"- Filled-in positions: {sum(interp)} of {frames} label frames rest on an interpolated "
                     "ceiling frame (route.mat `interpolated`).")
    res = [abs(float(r)) for c in clips for r in (c.get("sync_residuals_frames") or []) if isinstance(r, (int, float))]
    if res:
        lines.append(f"- Stream alignment: pulse residuals up to {max(res):.2f} wall frames.")
    reproj = [c["tracking"]["median_reproj_px"] for c in clips if isinstance(c.get("tracking"), dict)
              and isinstance(c["tracking"].get("median_reproj_px"), (int, float))]
    if reproj:
        lines.append(f"- Head-board tracking: median reprojection error {statistics.median(reproj):.3f} px.")
    return lines


def render_card(dataset: Path, manifest: dict[str, Any]) -> str:
    """The card's Markdown for ``dataset`` with ``manifest`` (pure: reads no file)."""
    dataset = Path(dataset)
    clips: list[dict[str, Any]] = manifest.get("clips", [])
    takes: list[dict[str, Any]] = manifest.get("takes", [])
    config: dict[str, Any] = manifest.get("config") or {}
    run = manifest.get("run") or {}
    version = (manifest.get("software") or {}).get("nlos-rig", "unknown")
    per_take: dict[tuple[str, str], int] = {}
    for c in clips:
        per_take[(c["session"], c["take"])] = per_take.get((c["session"], c["take"]), 0) + 1
    sessions = sorted({t["session"] for t in takes} | {c["session"] for c in clips})
    recs = [t.get("recording") or {} for t in takes]
    subjects = sorted({r["subject"] for r in recs if r.get("subject")})
    outfits = sorted({r["outfit"] for r in recs if r.get("outfit")})
    frames = sorted({int(c["frames"]) for c in clips if isinstance(c.get("frames"), int)})
    size = config.get("size_px", 128)
    counts = {s: sum(1 for c in clips if c["split"] == s) for s in SPLITS}
    n = len(clips)
    a_train, a_val = authors_split(n)
    L: list[str] = [
        # No folder name and no time: the same clips give the same card (when runs happened is in manifest.json's
        # `run` and `updated_at`), so a dataset made on a cluster equals a serial one byte for byte.
        "# Dataset card", "",
        f"Written by `rig process` (nlos-rig {version}) from `manifest.json`; rewritten on every run (edits here "
        "are overwritten). "
        f"Last run: {run.get('status', 'not recorded')}.", "",
        "## Contents", "",
        f"- {n} clip(s) of {', '.join(map(str, frames)) or '-'} frames in `real-shot/NNNN/` (and `real_shot/`, "
        f"the name the authors' loader opens: {manifest.get('alias', 'link')}), from {len(takes)} take(s) of "
        f"{len(sessions)} session(s): {', '.join(sessions) or '-'}.",
        f"- Subjects: {', '.join(subjects) or 'not recorded'}. Outfits: {', '.join(outfits) or 'not recorded'}.",
        f"- `video_128.npy`: uint8 (3, T, {size}, {size}), RGB, channels then time"
        + (", with `video_128_f16.npy` (float16, before rounding)" if config.get("high_precision") else "") + ". "
        "`route.mat`: `route` (T, 2) = (x / W, y / D) of the head board at the mid-exposure of each wall frame, "
        "`map_size` (1, 2) = [W, D] m, and `route_m`, `z_m`, `t_s`, `interpolated`, `source`.",
        f"- Cut: clips of {config.get('clip_frames', '?')} wall frames every {config.get('stride', '?')} frames "
        "between the start and stop marks.", "",
        "| session | take | split | clips | subject | outfit | wall fps | ceiling fps | crop (wall image) "
        "| room W x D (m) |",
        "|---|---|---|---|---|---|---|---|---|---|"]
    for t, rec in zip(takes, recs, strict=True):
        room = rec.get("room_size_m")
        room_text = f"{room[0]:g} x {room[1]:g}" if isinstance(room, list) and len(room) == 2 else "not recorded"
        k = per_take.get((t["session"], t["take"]), 0)
        L.append(f"| {t['session']} | {t['take']} | {t.get('split', '?')} | {k}"
                 f" | {rec.get('subject') or '-'} | {rec.get('outfit') or '-'} | {_fmt(rec.get('wall_fps'))}"
                 f" | {_fmt(rec.get('ceiling_fps'))} | {_crop_text(rec)} | {room_text} |")
    L += ["", "## Splits", "",
          f"- Ours (`manifest.json`, drawn per take from a hash of its name, never per clip): train {counts['train']}, "
          f"val {counts['val']}, test {counts['test']} clip(s).",
          f"- The authors' trainer draws its own: int({n} x {AUTHORS_TRAIN_RATIO}) = {a_train} training and {a_val} "
          f"validation clip(s) at random from every clip it finds (our test clips included), "
          f"{authors_train_batches(n)} training batch(es) of {AUTHORS_BATCH} (the last incomplete one dropped; "
          f"one needs {min_clips_for_authors()} clips)."]
    warnings = small_dataset_warnings(dataset, manifest)
    L += [f"- **Warning:** {w.split(': ', 1)[1]}" for w in warnings]
    L += ["", "## Label accuracy", "", *_label_accuracy(clips), "",
          "## Software", "",
          f"- nlos-rig {version}; settings (`manifest.json` `config`): clip_frames {config.get('clip_frames')}, "
          f"stride {config.get('stride')}, size_px {size}, max_fill {(config.get('clean') or {}).get('max_fill')}, "
          f"min_markers {(config.get('tracking') or {}).get('min_markers')}.",
          "- `rig verify DATASET` checks every file against the manifest's SHA-256.", "",
          "## Loading it", "",
          "`DATASET` below is this card's folder. With our trainer (the manifest's splits, frames as floats in "
          "[0, 1]):", "",
          "```shell",
          "rig train DATASET --out RUN",
          "```", "",
          "```python",
          "from model.data import ClipWindows",
          "train = ClipWindows(\"DATASET\", \"train\", window=128)  # items: (frames (T', 3, H, W), route (T', 2))",
          "```", "",
          f"With the authors' code (AgainstEntropy/NLOS-Track): their loader opens `ROOT/{AUTHORS_SUBSET}/`, "
          f"assumes {AUTHORS_FRAMES} frames per clip and passes the video on in its stored dtype; their PAC-Net and "
          "P-Net subtract frames before converting to float, so our uint8 differences wrap. Export a copy with "
          "signed videos (the dataset is not changed; route.mat files are linked):", "",
          "```shell",
          "rig export DATASET --for authors-code OUT   # --splits train,val keeps our test clips out",
          "```", "",
          f"then in their `configs/*.yaml`, `dataset_configs`: `dataset_root: OUT`, `data_type: {AUTHORS_SUBSET}`, "
          f"`train_ratio: {AUTHORS_TRAIN_RATIO}`, `route_len: {AUTHORS_WINDOW}` (their `TrackingDataset` takes no "
          "`total_len` or `noise_factor`), and `python train.py --model_name=PAC_Net`. Their model takes the frames "
          "as floats in [0, 255].", ""]
    return "\n".join(L)


def write_card(dataset: Path) -> Path | None:
    """Write ``DATASET/README.md`` from the manifest on disk (atomically) -> its path (None: not written).

    Not for a dataset that has never held a clip (a run whose takes all failed leaves only its manifest); one that
    had a card gets it rewritten even when it holds no clip now, so the card never describes clips that are gone.
    """
    manifest = load_manifest(Path(dataset))
    path = Path(dataset) / CARD
    if manifest is None or not (manifest["clips"] or path.exists()):
        return None
    atomic_write(path, render_card(Path(dataset), manifest))
    return path
