"""``rig train`` and ``torchrun -m model.train``: options over the config file, refusals, the loss going down on the
example's clips, two processes with gloo writing one set of checkpoints."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from model import build_model
from model.checkpoint import load_model, read_checkpoint
from model.config import TrainConfig, load_config
from model.data import ClipWindows
from model.errors import ModelInputError
from model.train import config_from_args, predict, tracking_loss, validate
from rig.cli import build_parser, main

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REPO = Path(__file__).resolve().parents[2]

# Narrow encoders (ResNet-18 of width 8: 8-64 channels instead of 64-512) and hidden 16 keep the steps fast and
# the checkpoints small (about 1 MB instead of 270 MB); what the tests check does not depend on the width.
NARROW: dict[str, int] = {"hidden": 16, "backbone_width": 8}
PLAIN = {"linear_init": "torch", "decoder_activation": "none"}


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_config_file_then_options_given(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "train.yaml"
    cfg.write_text(yaml.safe_dump({"optim": {"lr": 1e-3, "epochs": 5}, "data": {"window": 16},
                                   "model": {"options": {"warmup": 4, "hidden": 64}}}))
    parser = build_parser()
    args = parser.parse_args(["train", "D", "--out", str(tmp_path / "run"), "--config", str(cfg), "--epochs", "9",
                              "--warmup", "2"])
    config = config_from_args(args)
    assert config.optim.epochs == 9  # given: overrides the file
    assert config.optim.lr == 1e-3  # not given: the file's value stays
    assert config.data.window == 16 and config.model.options == {"warmup": 2, "hidden": 64}
    assert config.optim.batch_size == 32 and config.optim.weight_decay == 2e-3 and config.optim.alpha_v == 500
    assert load_config() == TrainConfig()  # the paper's recipe
    assert (TrainConfig().data.window, TrainConfig().optim.epochs) == (128, 70)

    cfg.write_text("optim:\n  lrr: 0.1\n")
    with pytest.raises(ModelInputError, match=r"train\.yaml: optim\.lrr: unknown key"):
        load_config(cfg)
    cfg.write_text("data:\n  window: long\n")
    with pytest.raises(ModelInputError, match=r"train\.yaml: data\.window: expected a whole number"):
        load_config(cfg)
    cfg.write_text("run:\n  device: tpu\n")
    with pytest.raises(ModelInputError, match=r"run\.device: expected auto, cpu, cuda"):
        load_config(cfg)
    with pytest.raises(ModelInputError, match=r"command line: optim\.learning_rate: unknown key"):
        load_config(None, {"optim.learning_rate": 1.0})
    # The command: a clear message and exit 2, no traceback.
    cfg.write_text("optim:\n  lrr: 0.1\n")
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "run"), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "optim.lrr: unknown key" in err and str(cfg) in err and "Traceback" not in err


def test_bad_input_exits_2_with_a_message(synthetic_dataset: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    code = main(["train", str(synthetic_dataset), "--out", str(tmp_path / "r"), "--window", "40", "--warmup", "0",
                 "--device", "cpu", "-q"])
    assert code == 2
    assert "fewer than the window of 40 frames" in capsys.readouterr().err
    code = main(["train", str(synthetic_dataset), "--out", str(tmp_path / "r"), "--model", "pacnet", "--warmup",
                 "-3", "--device", "cpu", "-q"])
    assert code == 2 and "warmup" in capsys.readouterr().err


def test_a_dataset_being_written_is_refused_naming_the_writer(synthetic_dataset: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    from tests.unit.nlos_core.lock_holder import holder

    with holder(synthetic_dataset, hold_s=60):
        code = main(["train", str(synthetic_dataset), "--out", str(tmp_path / "r"), "--device", "cpu", "-q",
                     "--wait", "0.5"])
    err = capsys.readouterr().err
    assert code == 75 and "being written by `rig process lab-b" in err and "waited 0.5 s" in err
    assert not (tmp_path / "r" / "last.pt").exists()


def test_training_steps_reduce_the_loss(example_dataset: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """`rig train`: ten steps on windows of the five simulator-recorded example clips (warm-up 2) lower the loss."""
    cfg = tmp_path / "train.yaml"
    # PyTorch's initialisation and a bare linear output: with the authors' N(0, 0.01) start at the room's centre
    # ten steps barely move the loss (a trainer test, not a conventions test: those are in test_conventions.py).
    cfg.write_text(yaml.safe_dump({"data": {"windows_per_clip": 8, "image_size": 32, "workers": 0},
                                   "model": {"options": {**NARROW, **PLAIN}}, "optim": {"epochs": 1, "batch_size": 4}}))
    run = tmp_path / "run"
    code = main(["train", str(example_dataset), "--out", str(run), "--config", str(cfg), "--window", "8",
                 "--image-size", "16", "--warmup", "2", "--lr", "2e-3", "--device", "cpu", "-q"])
    assert code == 0
    assert "1 epochs, 10 steps" in capsys.readouterr().out  # 5 clips x 8 windows / batch 4
    config = load_config(cfg, {"data.window": 8, "data.image_size": 16, "model.options.warmup": 2,
                               "optim.lr": 2e-3, "run.device": "cpu"})
    fixed = ClipWindows(example_dataset, "train", window=8, image_size=16, windows_per_clip=8, seed=99)
    frames = torch.stack([fixed[i][0] for i in range(8)])
    route = torch.stack([fixed[i][1] for i in range(8)])
    torch.manual_seed(config.run.seed)
    assert config.model.options == {**NARROW, **PLAIN, "warmup": 2}
    initial = build_model("pacnet", **config.model.options)  # the run's initial weights (same seed)
    trained, ckpt = load_model(run / "last.pt")
    losses = []
    with torch.no_grad():
        for net in (initial, trained):
            net.train()  # the loss the optimizer lowers (batch statistics)
            losses.append(tracking_loss(predict(net, frames, route), route[:, 2:], 500.0)[0].item())
    assert losses[1] < 0.7 * losses[0], losses
    assert ckpt["config"] == config.to_dict() == yaml.safe_load((run / "config.yaml").read_text())
    assert (ckpt["epoch"], ckpt["step"]) == (1, 10)
    assert ckpt["model"]["options"] == trained.model_options == {**NARROW, **PLAIN, "warmup": 2,
                                                                 "backbone": "resnet18", "warmup_routing": "warmup"}
    assert ckpt["best"] == {"metric": "train_loss", "value": ckpt["metrics"]["train_loss"], "epoch": 1}
    assert [r["epoch"] for r in rows(run)] == ["1"] and float(rows(run)[0]["train_loss"]) > 0


@pytest.mark.slow
def test_two_processes_with_gloo_write_one_set_of_checkpoints(synthetic_dataset: Path, tmp_path: Path) -> None:
    split_file = tmp_path / "split.json"  # two validation clips: one per rank
    split_file.write_text(json.dumps({"train": ["0000-0003"], "val": ["0004", "0005"]}))
    cfg = tmp_path / "train.yaml"
    cfg.write_text(yaml.safe_dump({"model": {"options": NARROW}}))
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
           "model.train", "--dataset", str(synthetic_dataset), "--out", str(run), "--epochs", "1",
           "--batch-size", "4", "--window", "8", "--image-size", "16", "--warmup", "0", "--workers", "1",
           "--device", "cpu", "--split-file", str(split_file), "--config", str(cfg), "-q"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["epoch_0001.pt"]
    assert sorted(p.name for p in run.iterdir()) == ["best.pt", "checkpoints", "config.yaml", "last.pt",
                                                    "metrics.csv", "metrics.png"]
    assert len(rows(run)) == 1 and rows(run)[0]["val_clips"] == "2"
    ckpt = read_checkpoint(run / "last.pt")
    # Four clips, two per rank: one optimizer step; all ranks stepped together.
    assert (ckpt["epoch"], ckpt["step"]) == (1, 1)
    # The gathered validation equals one process over both clips with the saved weights (a mean per clip).
    net, _ = load_model(run / "last.pt")
    val = ClipWindows(synthetic_dataset, clip_ids=["0004", "0005"], window=24, image_size=16, random=False)
    from model.train import _Dist

    single = validate(net, val, torch.device("cpu"), 1, _Dist(1, 0, 0))
    assert single["rms_x"] == pytest.approx(ckpt["metrics"]["val_rms_x"], rel=1e-5)
    assert single["clips"] == 2


def test_sigterm_saves_a_checkpoint_and_the_plots_then_exits_143(synthetic_dataset: Path, tmp_path: Path) -> None:
    """A cluster's pre-emption: SIGTERM to the process group of a real `rig train` (its data loader worker too)
    once it has set up (RUN/config.yaml)."""
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "rig.cli", "train", str(synthetic_dataset), "--out", str(run), "--epochs", "1000",
           "--window", "8", "--image-size", "16", "--warmup", "0", "--workers", "1", "--batch-size", "4",
           "--device", "cpu", "--set", "model.options.hidden=16", "--set", "model.options.backbone_width=8", "-q"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while not (run / "last.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert (run / "last.pt").exists(), proc.communicate(timeout=5)
        os.killpg(proc.pid, signal.SIGTERM)  # as a scheduler does: the trainer and its worker
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, err[-2000:]
    assert "Traceback" not in err
    lines = [t for t in err.splitlines() if t.startswith("rig train: ")]
    assert len(lines) == 1 and "interrupted by SIGTERM in epoch" in lines[0] and str(run / "interrupted.pt") in lines[0]
    ckpt = read_checkpoint(run / "interrupted.pt")
    assert ckpt["interrupted"]["signal"] == "SIGTERM" and ckpt["epoch"] >= 1 and len(rows(run)) == ckpt["epoch"]
    assert load_model(run / "interrupted.pt")[0].model_name == "pacnet"  # a checkpoint evaluate and live can load
    assert (run / "metrics.png").stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing written outside the run folder
    assert not list(run.rglob("*partial*"))
