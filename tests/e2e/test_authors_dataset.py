"""Our dataset as the authors' code (AgainstEntropy/NLOS-Track) reads it: the ``real_shot/`` alias, ``rig export
--for authors-code``, the too-small warnings and the dataset card, on the processed example (copied before any
change).

:class:`AuthorsStyleLoader` is written from what their code documents and does (see rig/package/export.py), not
copied from it: it opens ``ROOT/real_shot``, lists its folders sorted, loads ``video_128.npy`` in its stored
dtype, slices a window ``[s, s + L)`` with ``s`` in ``[0, 250 - L]`` from video, ``route`` and takes ``map_size``;
its split gives ``int(0.8 N)`` clips to training, batched with the last incomplete batch dropped; its P-encoder
input is the frame difference taken in the stored dtype, then made float.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from torch.utils.data import DataLoader, Dataset, random_split

from model.data import ClipWindows, splits
from rig.cli import main
from rig.package.alias import ALIAS
from rig.package.dataset import MANIFEST, SUBSET, verify

ROUTE_LEN = 128  # their configs/default.yaml
TOTAL_LEN = 250  # their TrackingDataset's real_shot length
BATCH = 32  # their train.py default


class AuthorsStyleLoader(Dataset[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]):
    """Items as the authors' TrackingDataset(data_type='real_shot') gives them: (video, route, map_size)."""

    def __init__(self, root: Path, route_len: int = ROUTE_LEN, seed: int = 0) -> None:
        self.folder = Path(root) / "real_shot"
        self.dirs = sorted(os.listdir(self.folder))
        self.route_len = route_len
        self.rng = random.Random(seed)

    def __len__(self) -> int:
        return len(self.dirs)

    def __getitem__(self, idx: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        start = self.rng.randint(0, TOTAL_LEN - self.route_len)
        return self.window(idx, start)

    def window(self, idx: int, start: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        clip = self.folder / self.dirs[idx]
        video = np.load(clip / "video_128.npy")[:, start:start + self.route_len]  # (3, T, H, W), stored dtype
        mat = scipy.io.loadmat(clip / "route.mat")
        route = mat["route"][start:start + self.route_len]
        return torch.from_numpy(video), torch.from_numpy(route).float(), torch.from_numpy(mat["map_size"]).float()


def p_encoder_input(video: torch.Tensor) -> torch.Tensor:
    """(B, 3, T, H, W) stored dtype -> (B, 3, T - 1, H, W) float: the difference taken before the conversion."""
    return torch.sub(video[:, :, 1:], video[:, :, :-1]).float()


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.is_symlink() and ALIAS not in p.relative_to(folder).parts}


def _copies(processed: tuple[Path, Path], where: Path) -> tuple[Path, Path]:
    """A copy of the processed session (with its results, so a rerun keeps the take) and of its dataset (links
    kept as links)."""
    session, dataset = where / "example", where / "ds"
    shutil.copytree(processed[0], session)
    shutil.copytree(processed[1], dataset, symlinks=True)
    return session, dataset


def _process(session: Path, dataset: Path, *extra: str) -> int:
    return main(["process", "-q", "--no-report", str(session), "--out", str(dataset), "--min-markers", "3", *extra])


def test_process_makes_real_shot_a_relative_link_and_verify_takes_it(processed_example: tuple[Path, Path]) -> None:
    dataset = processed_example[1]
    alias = dataset / ALIAS
    assert alias.is_symlink() and os.readlink(alias) == SUBSET  # relative: moves with the dataset
    assert json.loads((dataset / MANIFEST).read_text())["alias"] == "link"
    assert verify(dataset) == []  # neither the alias nor the card README.md counts as an extra
    assert (dataset / "README.md").is_file()
    assert splits(dataset, subset="real_shot") == splits(dataset)  # our reader takes either name


@pytest.mark.filterwarnings("ignore:Length of split at index 0 is 0")  # torch says it too: no training clip
def test_the_authors_loader_reads_our_clips_and_their_p_encoder_sees_wrapped_differences(
        processed_example: tuple[Path, Path]) -> None:
    dataset = processed_example[1]
    loader = AuthorsStyleLoader(dataset)
    assert loader.dirs == ["0000"]
    video, route, map_size = loader.window(0, TOTAL_LEN - ROUTE_LEN)  # the last window it can draw
    assert video.dtype == torch.uint8 and tuple(video.shape) == (3, ROUTE_LEN, 128, 128)
    assert tuple(route.shape) == (ROUTE_LEN, 2) and bool(((route >= 0) & (route <= 1)).all())
    assert map_size.tolist() == [[3.0, 2.5]]  # [W, D] of the example room
    whole = np.load(dataset / SUBSET / "0000" / "video_128.npy")
    assert whole.shape[1] == TOTAL_LEN
    mat = scipy.io.loadmat(dataset / SUBSET / "0000" / "route.mat")
    assert np.array_equal(video.numpy(), whole[:, TOTAL_LEN - ROUTE_LEN:])  # video and route windows aligned
    assert np.allclose(route.numpy(), mat["route"][TOTAL_LEN - ROUTE_LEN:])
    # uint8 differences wrap: a step down of 1 grey level reaches the P-encoder as 255.
    diff = p_encoder_input(torch.from_numpy(whole)[None])
    true = torch.from_numpy(whole[:, 1:].astype(np.int16) - whole[:, :-1].astype(np.int16))[None].float()
    wrapped = float((diff != true).float().mean())
    assert 0.1 < wrapped < 0.3 and float(true.abs().max()) < 40 and float(diff.max()) > 200
    # Their 80/20 split of one clip: no training clip, so no training batch at all.
    train, val = random_split(loader, [int(len(loader) * 0.8), len(loader) - int(len(loader) * 0.8)])
    assert (len(train), len(val)) == (0, 1)
    assert len(DataLoader(train, batch_size=BATCH, drop_last=True)) == 0


def test_export_writes_signed_videos_the_authors_loader_differences_correctly(
        processed_example: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dataset = processed_example[1]
    before = _tree(dataset)
    out = tmp_path / "for-authors"
    assert main(["export", str(dataset), "--for", "authors-code", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "1 clip(s)" in printed and "int16" in printed and "0 batches" in printed
    assert _tree(dataset) == before  # ours untouched
    assert (out / "real_shot").is_dir() and os.readlink(out / SUBSET) == "real_shot"
    ours, theirs = dataset / SUBSET / "0000", out / "real_shot" / "0000"
    assert os.stat(theirs / "route.mat").st_ino == os.stat(ours / "route.mat").st_ino  # linked, not copied
    video = np.load(theirs / "video_128.npy")
    assert video.dtype == np.int16 and np.array_equal(video, np.load(ours / "video_128.npy"))
    record = json.loads((out / "export.json").read_text())
    assert record["video_dtype"] == "int16" and [c["id"] for c in record["clips"]] == ["0000"]
    clip, _, _ = AuthorsStyleLoader(out).window(0, 0)
    diff = p_encoder_input(clip[None])
    v = video[:, :ROUTE_LEN].astype(np.int16)
    assert np.array_equal(diff[0].numpy(), (v[:, 1:] - v[:, :-1]).astype(np.float32))  # no wrap
    assert float(clip.float().min()) >= 0 and float(clip.float().max()) <= 255  # frames still [0, 255]


@pytest.mark.parametrize("where", ["inside", "non-empty", "tampered"])
def test_export_refuses_an_out_inside_the_dataset_not_empty_or_a_changed_clip(
        processed_example: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str) -> None:
    dataset, out = processed_example[1], tmp_path / "out"
    if where == "inside":
        out = dataset / "reports" / "export"
    elif where == "non-empty":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    else:
        dataset = tmp_path / "ds"
        shutil.copytree(processed_example[1], dataset, symlinks=True)
        (dataset / SUBSET / "0000" / "route.mat").write_bytes(b"changed")
    before = _tree(dataset)
    assert main(["export", str(dataset), "--for", "authors-code", str(out)]) == 2
    err = capsys.readouterr().err
    named = {"inside": f"{out}: inside the dataset", "non-empty": f"{out}: exists and is not empty",
             "tampered": f"{dataset / SUBSET / '0000' / 'route.mat'}: differs from the manifest"}[where]
    assert named in err and err.count("\n") == 1 and "Traceback" not in err
    assert _tree(dataset) == before and not (dataset / "reports" / "export").exists()
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] if where == "non-empty" else not out.exists()


def test_copy_alias_then_back_to_a_link(processed_example: tuple[Path, Path], tmp_path: Path) -> None:
    session, dataset = _copies(processed_example, tmp_path)
    assert _process(session, dataset, "--alias", "copy") == 0
    alias = dataset / ALIAS
    assert alias.is_dir() and not alias.is_symlink()
    assert _tree(dataset / ALIAS) == _tree(dataset / SUBSET)
    assert json.loads((dataset / MANIFEST).read_text())["alias"] == "copy" and verify(dataset) == []
    (alias / "0000" / "route.mat").write_bytes(b"stale")  # a copy that no longer matches is reported ...
    assert any("real_shot/0000: differs from the manifest" in p for p in verify(dataset))
    assert _process(session, dataset) == 0  # ... and brought up to date by the next run, which keeps the copy
    assert alias.is_dir() and not alias.is_symlink() and verify(dataset) == []
    assert _process(session, dataset, "--alias", "link") == 0
    assert alias.is_symlink() and os.readlink(alias) == SUBSET and verify(dataset) == []
    assert sorted(p.name for p in dataset.iterdir() if p.name.startswith(".real_shot")) == []


@pytest.mark.parametrize("what", ["file", "link elsewhere"])
def test_a_real_shot_that_is_not_ours_stops_the_run_before_any_work(processed_example: tuple[Path, Path],
                                                                    tmp_path: Path, what: str,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = _copies(processed_example, tmp_path)
    alias = dataset / ALIAS
    alias.unlink()
    if what == "file":  # what a link becomes where links are not supported (git core.symlinks=false, a FAT unzip)
        alias.write_text(SUBSET)
    else:
        (tmp_path / "other" / SUBSET).mkdir(parents=True)
        alias.symlink_to(tmp_path / "other" / SUBSET)
    before = _tree(dataset)
    assert _process(session, dataset) == 2
    out, err = capsys.readouterr()
    assert f"{alias}: " in err and err.count("\n") == 1 and "Traceback" not in out + err
    if what == "file":
        assert "a file, not an alias of real-shot/" in err and "--alias copy" in err
    else:
        assert f"a link to {tmp_path / 'other' / SUBSET}, not to real-shot/" in err
    assert _tree(dataset) == before  # the manifest does not even record a run
    assert alias.is_symlink() == (what != "file")


def test_a_rerun_rewrites_the_card_and_warns_the_dataset_is_too_small(processed_example: tuple[Path, Path],
                                                                      tmp_path: Path,
                                                                      caplog: pytest.LogCaptureFixture) -> None:
    session, dataset = _copies(processed_example, tmp_path)
    (dataset / "README.md").write_text("edited by hand")
    (dataset / ALIAS).unlink()
    with caplog.at_level(logging.WARNING):
        assert _process(session, dataset) == 0
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert "val, test empty" in logged and "0 training batches" in logged and "at least 40 clips" in logged
    assert os.readlink(dataset / ALIAS) == SUBSET  # made again
    card = (dataset / "README.md").read_text()
    for fact in ("1 clip(s) of 250 frames", "1 take(s) of 1 session(s): example", "Subjects: sim-subject",
                 "Outfits: blue-coat", "| example | take01 | train | 1 | sim-subject | blue-coat | 25 | 25 | square "
                 "120 px at (20, 0) | 3 x 2.5 |", "train 1, val 0, test 0", "0 training batch(es)",
                 "Position error of the labels (error budget, 1 of 1 clips): RMS", "nlos-rig ",
                 "Last run: complete", "rig train DATASET", "ClipWindows", "rig export DATASET --for authors-code OUT",
                 "data_type: real_shot"):
        assert fact in card, fact
    assert verify(dataset) == []


def test_our_reader_takes_a_dataset_holding_real_shot_alone(processed_example: tuple[Path, Path],
                                                            tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    shutil.copytree(processed_example[1], dataset)  # follows the link: real_shot/ is a folder here
    shutil.rmtree(dataset / SUBSET)
    assert splits(dataset)["train"] == ["0000"]
    item = ClipWindows(dataset, "train", window=16)[0]
    assert tuple(item[0].shape) == (16, 3, 128, 128)
