"""`rig process` on the committed example session: clips to the contract, routes against truth, resume, refusals."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from rig.cli import main
from rig.groundtruth.clean import CleanConfig, clean_track
from rig.package.clips import clip_ranges, walk_window
from rig.package.dataset import SUBSET, read_clip, verify


@pytest.fixture(scope="module")
def processed(example_session: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("process")
    session = root / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed"))
    dataset = root / "dataset"
    # Three markers give the pose while a hand covers one (the default policy is tested below).
    assert main(["process", "-q", str(session), "--out", str(dataset), "--min-markers", "3"]) == 0
    return session, dataset


def test_clips_follow_the_contract(processed: tuple[Path, Path]) -> None:
    _, dataset = processed
    folders = sorted((dataset / SUBSET).iterdir())
    assert [f.name for f in folders] == ["0000"]
    video, mat = read_clip(folders[0])
    assert video.dtype == np.uint8 and video.shape == (3, 250, 128, 128)
    assert mat["route"].shape == (250, 2) and mat["map_size"].tolist() == [[3.0, 2.5]]
    assert np.all((mat["route"] >= 0) & (mat["route"] <= 1))
    assert np.allclose(mat["route"] * mat["map_size"], mat["route_m"])
    # The public loader's slicing: channels first, then time.
    start = 17
    window = video[:, start:start + 64]
    assert window.shape == (3, 64, 128, 128) and window.std() > 0
    assert verify(dataset) == []


def test_verify_command_finds_a_changed_file(processed: tuple[Path, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    _, dataset = processed
    copy = tmp_path / "d"
    shutil.copytree(dataset, copy)
    assert main(["verify", str(copy)]) == 0
    assert "every file verifies" in capsys.readouterr().out
    route = copy / SUBSET / "0000" / "route.mat"
    route.write_bytes(route.read_bytes()[:-8] + b"\0" * 8)
    assert main(["verify", str(copy)]) == 1
    assert "route.mat: checksum differs" in capsys.readouterr().out


def test_routes_match_ground_truth(processed: tuple[Path, Path]) -> None:
    session, dataset = processed
    mat = scipy.io.loadmat(dataset / SUBSET / "0000" / "route.mat")
    source = json.loads(str(mat["source"][0]))
    a, b = source["wall_frames"]
    with (session / "truth" / "take01" / "wall.csv").open(newline="") as fh:
        truth = np.array([[float(r["x_m"]), float(r["y_m"])] for r in csv.DictReader(fh)])[a:b]
    err_mm = 1000 * np.linalg.norm(mat["route_m"] - truth, axis=1)
    # Within the tracking target (RMS 2 mm, max 6 mm); measured 0.9 mm RMS, 5.5 mm max. The example fires
    # trains of three pulses at each mark: with single pulses the ceiling's 0.35 shutter would leave the
    # sync +-0.3 frames uncertain, about 3 mm RMS here.
    assert np.sqrt(np.mean(err_mm ** 2)) <= 2.0 and err_mm.max() <= 6.0, (err_mm.mean(), err_mm.max())
    # Only frames strictly between the start and stop marks (three pulses each).
    sync = json.loads((session / "processed" / "take01" / "sync.json").read_text())
    assert len(sync["wall"]["pulse_onsets"]) == 6
    assert a >= sync["wall"]["pulse_ends"][2] + 1 and b <= sync["wall"]["pulse_onsets"][3] - 1


def test_manifest_and_report(processed: tuple[Path, Path]) -> None:
    _, dataset = processed
    manifest = json.loads((dataset / "manifest.json").read_text())
    clip = manifest["clips"][0]
    assert clip["session"] == "example" and clip["take"] == "take01" and clip["frames"] == 250
    assert set(clip["sha256"]) == {"video_128.npy", "route.mat"}
    assert manifest["config"]["clip_frames"] == 250 and manifest["config"]["tracking"]["min_markers"] == 3
    assert manifest["splits"][clip["split"]] == ["0000"]
    assert clip["tracking"]["measured"] > 300 and "nlos-rig" in manifest["software"]
    assert (dataset / "reports" / "example_take01.png").stat().st_size > 20_000


def test_rerun_resumes_and_other_settings_are_refused(processed: tuple[Path, Path],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = processed
    before = (dataset / "manifest.json").read_text()
    assert main(["process", "-q", str(session), "--out", str(dataset), "--min-markers", "3"]) == 0
    assert "1 take(s) already in the dataset" in capsys.readouterr().out
    assert json.loads((dataset / "manifest.json").read_text())["clips"] == json.loads(before)["clips"]
    assert main(["process", "-q", str(session), "--out", str(dataset), "--min-markers", "3",
                 "--clip-frames", "100"]) == 2
    err = capsys.readouterr().err
    assert "manifest.json" in err and "--force" in err
    assert json.loads((dataset / "manifest.json").read_text())["clips"] == json.loads(before)["clips"]


def test_a_run_killed_while_moving_clips_is_redone(processed: tuple[Path, Path], tmp_path: Path) -> None:
    session, dataset = processed
    copy = tmp_path / "dataset"
    shutil.copytree(dataset, copy)
    # Killed after the manifest named the clip, before its folder was moved in; and a stale staging copy.
    shutil.rmtree(copy / SUBSET / "0000")
    (copy / ".staging" / "example-take01" / "0").mkdir(parents=True)
    assert verify(copy) != []
    assert main(["process", "-q", "--no-report", str(session), "--out", str(copy), "--min-markers", "3"]) == 0
    assert verify(copy) == [] and not (copy / ".staging").exists()
    assert sorted(p.name for p in (copy / SUBSET).iterdir()) == ["0000"]


def test_shorter_clips_with_stride_and_high_precision(processed: tuple[Path, Path], tmp_path: Path) -> None:
    session, _ = processed
    out = tmp_path / "short"
    assert main(["process", "-q", "--no-report", str(session), "--out", str(out), "--min-markers", "3",
                 "--clip-frames", "100", "--stride", "50", "--high-precision"]) == 0
    clips = sorted((out / SUBSET).iterdir())
    assert len(clips) == 4  # 267 frames between the marks: starts 0, 50, 100, 150
    hi = np.load(clips[0] / "video_128_f16.npy")
    lo = np.load(clips[0] / "video_128.npy")
    assert hi.dtype == np.float16 and hi.shape == lo.shape == (3, 100, 128, 128)
    assert np.abs(hi.astype(np.float32) - lo).max() <= 0.5 + 1e-3 and np.any(hi != np.rint(hi))
    assert verify(out) == []


def test_default_policy_leaves_covered_marker_frames_out(processed: tuple[Path, Path], tmp_path: Path) -> None:
    # With all four markers required (the paper's rule), frames with a hand over a marker are not measured:
    # filled when the run is short, splitting the take when it is long; never in a clip as measured.
    session, dataset = processed
    copy = tmp_path / "s"
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("processed"))
    out = tmp_path / "d"
    assert main(["process", "-q", "--no-report", str(copy), "--out", str(out)]) == 0
    strict = json.loads((out / "manifest.json").read_text())["takes"][0]["clean"]
    relaxed = json.loads((dataset / "manifest.json").read_text())["takes"][0]["clean"]
    with (session / "truth" / "take01" / "ceiling.csv").open(newline="") as fh:
        covered = sum(1 for r in csv.DictReader(fh) if r["hidden_markers"])
    assert covered >= 10
    assert relaxed["measured"] - strict["measured"] >= covered - 2
    assert strict["filled"] + strict["unfilled"] > relaxed["filled"] + relaxed["unfilled"]
    assert verify(out) == []


def test_clip_cutting_never_straddles_a_gap() -> None:
    usable = np.ones(300, dtype=bool)
    usable[120:131] = False
    clips = clip_ranges(usable, (10, 290), 50, 25)
    assert clips and all(usable[a:b].all() for a, b in clips)
    assert all(b <= 120 or a >= 131 for a, b in clips)
    assert all(a >= 10 and b <= 290 for a, b in clips)
    assert walk_window(np.array([20.3, 280.6]), np.array([25.3, 285.6]), 1, 300, 1) == (27, 279)
    with pytest.raises(ValueError, match="start and a stop mark"):
        walk_window(np.array([20.3]), np.array([25.3]), 1, 300)


def test_cleaning_fills_nine_but_not_ten() -> None:
    n = 60
    xyz = np.column_stack([np.linspace(0, 1, n), np.linspace(1, 2, n), np.full(n, 1.7)])
    valid = np.ones(n, dtype=bool)
    valid[10:19] = False  # 9 missing
    valid[30:40] = False  # 10 missing
    cleaned = clean_track(np.where(valid[:, None], xyz, np.nan), valid, 25.0, CleanConfig())
    assert cleaned.filled[10:19].all() and not cleaned.filled[30:40].any()
    assert np.allclose(cleaned.xyz_m[10:19], xyz[10:19])


def test_several_sessions_in_worker_processes(processed: tuple[Path, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    session, _ = processed
    copies = []
    for name in ("lab-a", "lab-b"):
        copy = tmp_path / name
        shutil.copytree(session, copy, ignore=shutil.ignore_patterns("processed"))
        manifest = yaml.safe_load((copy / "session.yaml").read_text())
        manifest["name"] = name
        (copy / "session.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
        copies.append(str(copy))
    out = tmp_path / "d"
    assert main(["process", "-q", "--no-report", *copies, "--out", str(out), "--min-markers", "3",
                 "--jobs", "2"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert [(c["id"], c["session"]) for c in manifest["clips"]] == [("0000", "lab-a"), ("0001", "lab-b")]
    assert verify(out) == []
    # Two sessions under one name would file their clips together: refused.
    assert main(["process", "-q", copies[0], copies[0], "--out", str(tmp_path / "e")]) == 2
    assert "also the name of" in capsys.readouterr().err


def test_clips_load_like_the_public_loader_and_train_pacnet(processed: tuple[Path, Path]) -> None:
    import torch

    from model import build_model

    _, dataset = processed
    folder = dataset / SUBSET / "0000"
    # What the public NLOS-Track loader does: np.load the video, loadmat the route, a random T' window.
    video = np.load(folder / "video_128.npy")
    mat = scipy.io.loadmat(folder / "route.mat")
    route, map_size = mat["route"], mat["map_size"]
    assert route.shape[0] == video.shape[1] and map_size.shape == (1, 2)
    rng = np.random.default_rng(3)
    T, W = 12, 4
    starts = rng.integers(0, video.shape[1] - T, 2)  # two windows: a batch of 2
    frames = torch.stack([torch.from_numpy(video[:, s:s + T]).permute(1, 0, 2, 3) for s in starts]).float() / 255.0
    target = torch.stack([torch.from_numpy(route[s + W:s + T]) for s in starts]).float()
    torch.manual_seed(0)
    net = build_model("pacnet", warmup=W, backbone_width=8)  # narrow encoders: the same code, 1/64 the work
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, weight_decay=2e-3)
    losses = []
    for _ in range(5):
        pred = net(frames)
        loss = torch.nn.functional.mse_loss(pred, target) + 500 * torch.nn.functional.mse_loss(
            pred.diff(dim=1), target.diff(dim=1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.9 * losses[0], losses


def test_stride_defaults_to_the_clip_length() -> None:
    from nlos_core.config import load_dataclass
    from rig.package.take import PackageConfig

    assert PackageConfig().stride == 250
    assert load_dataclass(PackageConfig, {"clip_frames": 64}, "options").stride == 64  # not 250: no gaps
    assert load_dataclass(PackageConfig, {"clip_frames": 64, "stride": 32}, "options").stride == 32
