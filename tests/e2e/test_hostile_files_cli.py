"""Hostile files (issue 13, items 7, 12 and 13) through the ``rig`` command: each gives one line naming the file,
a non-zero exit and no traceback, within 10 s and 1 GiB of address space (a second process under RLIMIT_AS)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import pytest
import torch

from rig.cli import main
from rig.media.rawvideo import RawVideoWriter
from rig.media.timestamps import format_row

REPO = Path(__file__).resolve().parents[2]
LIMIT_BYTES = 1 << 30

# Runs the rig command in a process that may use 1 GiB of address space: an allocation sized by a hostile value
# (7 TiB for a sensor counter jump, billions of items for YAML aliases) fails there as a MemoryError traceback.
LIMITED = textwrap.dedent(f"""
    import resource, sys
    resource.setrlimit(resource.RLIMIT_AS, ({LIMIT_BYTES}, {LIMIT_BYTES}))
    from rig.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def rig_limited(*args: str) -> tuple[subprocess.CompletedProcess[str], float]:
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", LIMITED, *args], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    return out, time.perf_counter() - start


def billion_laughs(levels: int = 9) -> str:
    """A camera_info of < 1 kB whose camera_matrix.data expands to 9**levels numbers."""
    lines = ["image_width: 800", "image_height: 600", "camera_name: ceiling", "l0: &l0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    lines += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, levels)]
    lines += [f"camera_matrix: {{rows: 3, cols: 3, data: *l{levels - 1}}}", "distortion_model: plumb_bob",
              "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}"]
    return "\n".join(lines) + "\n"


def hostile_copy(example: Path, root: Path) -> Path:
    """The example session with a billion-laughs camera_info, a raw wall video whose header says fps Infinity,
    a binary wall timestamps CSV and a ceiling timestamps CSV whose sensor counter jumps by 1e12."""
    session = root / "hostile"
    shutil.copytree(example, session, ignore=shutil.ignore_patterns("processed", "truth"))
    (session / "calibration" / "ceiling_camera_info.yaml").write_text(billion_laughs())
    raw = session / "raw" / "take01"
    cap = cv2.VideoCapture(str(raw / "wall.mkv"))
    with RawVideoWriter(raw / "wall.rawv", 25.0, (160, 120)) as writer:
        for _ in range(10):
            ok, frame = cap.read()
            assert ok
            writer.write(frame)
    cap.release()
    data = (raw / "wall.rawv").read_bytes()
    (raw / "wall.rawv").write_bytes(data.replace(b'"fps": 25.0', b'"fps": Infinity', 1))
    (raw / "wall_timestamps.csv").write_bytes(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR\xff\xfe" * 64)
    ceiling = (raw / "ceiling_timestamps.csv").read_text().splitlines(keepends=True)
    t0 = int(ceiling[-1].split(",")[3])
    ceiling.append(format_row(len(ceiling) - 1, 10**12, t0 + 1, t0 + 2, None))
    (raw / "ceiling_timestamps.csv").write_text("".join(ceiling))
    manifest = session / "session.yaml"
    text = manifest.read_text().replace("wall: raw/take01/wall.mkv", "wall: raw/take01/wall.rawv, "
                                        "wall_timestamps: raw/take01/wall_timestamps.csv")
    manifest.write_text(text.replace("codec: FFV1", "codec: RAW"))
    (raw / "wall.mkv").unlink()
    return session


def test_rig_check_refuses_each_hostile_file_fast_and_small(example_session: Path, tmp_path: Path) -> None:
    session = hostile_copy(example_session, tmp_path)
    out, elapsed = rig_limited("check", str(session))
    text = out.stdout + out.stderr
    assert out.returncode == 1, text
    assert "Traceback" not in text and elapsed < 10.0
    # 700 bytes of YAML anchors took 51 s and 3 GB; a 1e12 counter jump asked for 7.28 TiB; Infinity overflowed.
    assert "calibration/ceiling_camera_info.yaml: line 4: an anchor (&l0) is not accepted" in text
    assert "raw/take01/ceiling_timestamps.csv: line 378: sensor_frame jumps from 378 to 1000000000000" in text
    assert "raw/take01/wall_timestamps.csv: is not a timestamps CSV: not UTF-8 text" in text
    assert "raw/take01/wall.rawv: raw video header fps: expected a finite frame rate" in text


@pytest.mark.parametrize(("change", "message"), [
    (lambda t: t.replace("subject: sim-subject\n", "subject: sim-subject\nname: elsewhere\n"),
     "session.yaml: line 6: duplicate key 'name' (first given at line 3)"),
    (lambda t: t.replace("    fps: 25.0\n", "    fps: 25.0\n    fps: 12.5\n", 1),
     "session.yaml: line 11: duplicate key 'fps' (first given at line 10)"),
    (lambda t: t + "#" * (1 << 20) + "\n", "session.yaml: is larger than the 1048576 bytes (1 MiB)"),
    (lambda t: t.replace("room_size_m: [3.0, 2.5]", "room_size_m: &size [3.0, 2.5]\nsize2: *size"),
     "session.yaml: line 4: an anchor (&size) is not accepted"),
])
def test_rig_check_refuses_a_manifest_the_strict_loader_refuses(example_session: Path, tmp_path: Path, change: object,
                                                                 message: str, capsys: pytest.CaptureFixture[str]
                                                                 ) -> None:
    folder = tmp_path / "s"
    folder.mkdir()
    manifest = folder / "session.yaml"
    manifest.write_text(change((example_session / "session.yaml").read_text()))  # type: ignore[operator]
    assert main(["check", str(folder)]) == 1
    captured = capsys.readouterr()
    assert message in captured.out and "Traceback" not in captured.out + captured.err


# --------------------------------------------------------------------------------------------- model files


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.unit.model.test_evaluate import PAC, make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("run") / "best.pt", "pacnet", **PAC)


@pytest.mark.usefixtures("one_torch_thread")
def test_rig_evaluate_refuses_a_crafted_or_diverged_checkpoint(small_ckpt: Path, synthetic_dataset: Path,
                                                               tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                               ) -> None:
    ckpt = torch.load(small_ckpt, weights_only=True)
    crafted = tmp_path / "crafted.pt"
    torch.save({**ckpt, "config": "data"}, crafted)  # was an AttributeError traceback
    assert main(["evaluate", str(crafted), str(synthetic_dataset), "--out", str(tmp_path / "ev1"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "crafted.pt: key 'config': expected a mapping, got str" in err and "Traceback" not in err
    torch.save({**ckpt, "config": {"data": [1, 2]}}, crafted)
    assert main(["evaluate", str(crafted), str(synthetic_dataset), "--out", str(tmp_path / "ev1"), "-q"]) == 2
    assert "crafted.pt: key 'config.data': expected a mapping, got list" in capsys.readouterr().err

    diverged = tmp_path / "diverged.pt"
    nan_weights = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                   for k, v in ckpt["state_dict"].items()}
    torch.save({**ckpt, "state_dict": nan_weights}, diverged)  # wrote null metrics, then crashed in matplotlib
    out = tmp_path / "ev2"
    assert main(["evaluate", str(diverged), str(synthetic_dataset), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "diverged.pt: the model's outputs are not finite (NaN or inf)" in err and "weights are NaN" in err
    assert "Traceback" not in err and not out.exists()  # nothing written that looks like results


@pytest.mark.usefixtures("one_torch_thread")
def test_rig_train_refuses_backbone_weights_that_are_not_plain_weights(synthetic_dataset: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    pickled = tmp_path / "object.pt"
    torch.save({"conv1.weight": Path("/etc/passwd")}, pickled)  # a pickled object: weights_only refuses it
    text = tmp_path / "notes.pt"
    text.write_text("these are not weights\n")
    strings = tmp_path / "strings.pt"
    torch.save({"conv1.weight": "w"}, strings)
    for bad in (pickled, text, strings):
        code = main(["train", str(synthetic_dataset), "--out", str(tmp_path / f"run-{bad.stem}"), "--window", "8",
                     "--model", "cnn", "--set", "model.options.backbone=resnet18", "--device", "cpu", "-q",
                     "--backbone-weights", str(bad)])  # one ResNet-18 encoder: the quickest model to build
        err = capsys.readouterr().err
        assert code == 2, err
        assert f"{bad}: not a file of plain weights (a state_dict" in err and "Traceback" not in err
        assert not list((tmp_path / f"run-{bad.stem}").glob("**/*.pt"))  # refused before any checkpoint
