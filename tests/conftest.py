"""Shared fixtures: seeded generators, the fixture sessions every test stands on, and what the pipeline makes of
the example session, computed once per test run and shared by tests/stages and tests/e2e.

- ``example_session``: the committed session in capture_sessions/example (recorded once by the
  simulator, so tests run against files that exist independently of today's simulator code).
- ``sim_session``: a small session simulated afresh (seeded) once per test run.
- ``processed_example``: `rig process` run once on a copy of the example -> (session copy, dataset).
- ``tracked_example``: `rig track` (the default policy) run once on the example take -> its track CSV.
- ``example_dataset``: the processed example packaged once more, into 50-frame clips, reusing its tracking and sync.
- ``synthetic_dataset``: six short clips written with numpy/scipy in the packaged layout.

Everything session-scoped here is read-only: a test that changes files copies them first.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.io
import yaml

from rig.sim.config import build_config
from rig.sim.session import simulate_session

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "capture_sessions" / "example"

ManifestEditor = Callable[[Path, Callable[[dict[str, Any]], None]], None]


@pytest.fixture(scope="session", autouse=True)
def digest_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """File digests are remembered in a folder of this run, not in the user's ~/.cache."""
    folder = tmp_path_factory.mktemp("digest-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("NLOS_RIG_CACHE", str(folder))
    yield folder
    mp.undo()


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test sees the same pseudo-random data."""
    return np.random.default_rng(20240501)


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Two shared cores: one torch thread per test process keeps the steps fast and repeatable."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------------- sessions


@pytest.fixture(scope="session")
def example_session() -> Path:
    """The committed example session (read-only: copy it before changing anything)."""
    if not (EXAMPLE / "session.yaml").is_file():
        pytest.fail(f"the committed example session is missing from {EXAMPLE}")
    return EXAMPLE


@pytest.fixture(scope="session")
def sim_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated session (preset tiny, seed 7, with dropped ceiling frames and a rolling wall shutter)."""
    out = tmp_path_factory.mktemp("sim") / "tiny"
    cfg = build_config("tiny", overrides={"seed": 7, "ceiling": {"drop_frames": [40, 41, 90]},
                                          "wall": {"timestamps": True}})
    simulate_session(out, cfg)
    return out


def read_manifest(folder: Path) -> dict[str, Any]:
    """The session.yaml of ``folder`` as plain data (comments dropped)."""
    data = yaml.safe_load((folder / "session.yaml").read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


def write_manifest(folder: Path, data: dict[str, Any]) -> None:
    (folder / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


@pytest.fixture
def edit_manifest() -> ManifestEditor:
    """-> ``edit(folder, change)``: load session.yaml, let ``change`` mutate the dict, write it back."""

    def edit(folder: Path, change: Callable[[dict[str, Any]], None]) -> None:
        data = read_manifest(folder)
        change(data)
        write_manifest(folder, data)

    return edit


# ---------------------------------------------------------------- the example, processed once per test run


@pytest.fixture(scope="session")
def processed_example(example_session: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """`rig process` on a copy of the example session -> (session copy, dataset) (read-only: copy before changing).

    Three markers give the pose while a hand covers one (the default policy is tested in e2e/test_process_cli.py).
    The session copy keeps processed/take01/{track.csv, track.h5, sync.json}: a copy of it made with
    shutil.copytree (which keeps the file times) reuses them where the settings match.
    """
    from rig.cli import main

    root = tmp_path_factory.mktemp("process")
    session = root / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed"))
    dataset = root / "dataset"
    assert main(["process", "-q", str(session), "--out", str(dataset), "--min-markers", "3"]) == 0
    return session, dataset


@pytest.fixture(scope="session")
def example_dataset(processed_example: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example session packaged by `rig process` into clips of 50 frames (five clips, one take, so all in train).

    Made from a copy of the processed example: its tracking and sync are reused, only the clips are cut anew.
    """
    from rig.cli import main

    root = tmp_path_factory.mktemp("example")
    session = root / "example"
    shutil.copytree(processed_example[0], session)  # with processed/: tracking and sync are reused
    dataset = root / "dataset"
    code = main(["process", "-q", "--no-report", str(session), "--out", str(dataset), "--min-markers", "3",
                 "--clip-frames", "50"])
    assert code == 0
    return dataset


@dataclass(frozen=True)
class Truth:
    xy_m: np.ndarray  # (N, 2) board origin at mid-exposure
    clear: np.ndarray  # (N,) whole board in view, no marker covered
    covered: np.ndarray  # (N,) some marker covered by a hand


def load_truth(session: Path, take: str = "take01") -> Truth:
    """The simulator's ground truth of the head board in each ceiling frame of ``take``."""
    with (session / "truth" / take / "ceiling.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    xy = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    covered = np.array([bool(r["hidden_markers"]) for r in rows])
    clear = np.array([r["board_in_view"] == "1" for r in rows]) & ~covered
    return Truth(xy, clear, covered)


def track_args(session: Path, video: Path | None = None, board: Path | None = None,
               intrinsics: Path | None = None) -> list[str]:
    """`rig track` arguments for take01 of ``session`` (the video, intrinsics and board replaceable)."""
    cal = session / "calibration"
    return [str(video or session / "raw" / "take01" / "ceiling.avi"),
            "--intrinsics", str(intrinsics or cal / "ceiling_camera_info.yaml"), "--room", str(cal / "room.yaml"),
            "--board", str(board or cal / "head_board.yaml")]


@pytest.fixture(scope="session")
def tracked_example(example_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`rig track` on the example take (all four markers required) -> take01.csv, beside it take01.h5 and
    take01_track.png (read-only)."""
    from rig.cli import main

    out = tmp_path_factory.mktemp("track") / "take01.csv"
    assert main(["track", "-q", *track_args(example_session), "--out", str(out)]) == 0
    return out


# ---------------------------------------------------------------------------- datasets for the model tests

SYNTH_FRAMES = 24
SYNTH_SIZE = 64
SYNTH_TAKES = (("A", "train"), ("A", "train"), ("B", "train"), ("B", "train"), ("C", "val"), ("D", "test"))


def synthetic_route(rng: np.random.Generator, frames: int) -> np.ndarray:
    """(T, 2) route in (0.15, 0.85): a smooth wander (velocity random walk, reflected at the edges)."""
    p = rng.uniform(0.3, 0.7, 2)
    v = rng.normal(0, 0.02, 2)
    out = np.empty((frames, 2))
    for t in range(frames):
        v = 0.8 * v + rng.normal(0, 0.01, 2)
        p = p + v
        for k in range(2):
            if not 0.15 < p[k] < 0.85:
                v[k] = -v[k]
                p[k] = np.clip(p[k], 0.15, 0.85)
        out[t] = p
    return out


def write_clip(folder: Path, route: np.ndarray, size: int, rng: np.random.Generator,
               map_size: tuple[float, float] = (4.0, 3.0)) -> None:
    """Clip folder in the contract layout: video_128.npy (3, T, S, S) uint8 and route.mat (route, map_size)."""
    folder.mkdir(parents=True)
    T = route.shape[0]
    yy, xx = np.mgrid[0:size, 0:size] / size
    video = np.empty((3, T, size, size), dtype=np.uint8)
    for t, (x, y) in enumerate(route):
        blob = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 0.08**2))
        img = 30 + 180 * blob + rng.normal(0, 2, (size, size))
        for c, gain in enumerate((1.0, 0.9, 0.8)):
            video[c, t] = np.clip(img * gain, 0, 255).astype(np.uint8)
    np.save(folder / "video_128.npy", video)
    scipy.io.savemat(folder / "route.mat", {"route": route, "map_size": np.array([map_size], dtype=np.float64)})


def write_synthetic_dataset(root: Path, seed: int = 3, frames: int = SYNTH_FRAMES, size: int = SYNTH_SIZE) -> Path:
    rng = np.random.default_rng(seed)
    clips = []
    for i, (take, split) in enumerate(SYNTH_TAKES):
        cid = f"{i:04d}"
        write_clip(root / "real-shot" / cid, synthetic_route(rng, frames), size, rng)
        clips.append({"id": cid, "split": split, "session": "synthetic", "take": take, "frames": frames})
    manifest = {"format": "NLOS-Track real-shot", "clips": clips,
                "splits": {s: [c["id"] for c in clips if c["split"] == s] for s in ("train", "val", "test")}}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return root


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six clips of 24 frames at 64 x 64 (read-only: copy before changing).

    A bright blob on the wall at the walker's (smoothly wandering) position, so the frames carry the route. Splits
    by take in manifest.json: takes A, B (clips 0000-0003) train, take C (0004) val, take D (0005) test.
    """
    return write_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "dataset")
