"""The trainer's safe defaults: 3 epoch checkpoints kept besides best.pt and last.pt, workers min(4, CPUs - 1),
empty splits said aloud, a finished run extended by --resume --epochs N, Ctrl-C saving where it was.

SIGTERM to a real `rig train` process is in tests/e2e/test_train_cli.py."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from model.checkpoint import read_checkpoint, save_checkpoint
from model.config import TrainConfig, default_workers, load_config
from model.errors import ModelInputError
from model.train import _build, _prune, config_from_args, train
from rig.cli import build_parser, main

NARROW = {"hidden": 16, "backbone_width": 8}
TINY: dict[str, Any] = {"data.window": 8, "data.image_size": 16, "data.workers": 0, "optim.batch_size": 4,
                        "optim.epochs": 2, "model.options.warmup": 0, "run.device": "cpu", "run.val_batch_size": 1,
                        **{f"model.options.{k}": v for k, v in NARROW.items()}}
TINY_ARGS = ["--window", "8", "--image-size", "16", "--workers", "0", "--batch-size", "4", "--warmup", "0",
             "--device", "cpu", "--set", "model.options.hidden=16", "--set", "model.options.backbone_width=8",
             "--set", "run.val_batch_size=1", "-q"]


def lrs(run: Path) -> list[float]:
    with (run / "metrics.csv").open(newline="") as f:
        return [float(r["lr"]) for r in csv.DictReader(f)]


def test_defaults_keep_3_checkpoints_and_leave_a_core_free(tmp_path: Path) -> None:
    assert TrainConfig().run.keep_checkpoints == 3 and TrainConfig().data.workers is None
    cpus = len(os.sched_getaffinity(0))
    assert default_workers(1) == max(0, min(4, cpus - 1)) and default_workers(cpus) == 0
    args = build_parser().parse_args(["train", "D", "--out", "R", "--keep-checkpoints", "all"])
    assert config_from_args(args).run.keep_checkpoints is None  # keep all
    args = build_parser().parse_args(["train", "D", "--out", "R", "--keep-checkpoints", "5"])
    assert config_from_args(args).run.keep_checkpoints == 5
    for n in range(1, 6):
        (tmp_path / f"epoch_{n:04d}.pt").write_bytes(b"")
    _prune(tmp_path, None)
    assert len(list(tmp_path.iterdir())) == 5
    _prune(tmp_path, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch_0003.pt", "epoch_0004.pt", "epoch_0005.pt"]


def test_resume_with_more_epochs_extends_a_finished_run(synthetic_dataset: Path, tmp_path: Path,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    split = tmp_path / "split.json"  # no validation or test clips
    split.write_text(json.dumps({"train": ["0000-0003"]}))
    run = tmp_path / "run"
    settings = {**TINY, "data.split_file": str(split), "optim.epochs": 1}
    with caplog.at_level(logging.WARNING, logger="model.train"):
        train(load_config(None, settings), synthetic_dataset, run, progress=False)
    assert "the val split has no clips (train 4, val 0, test 0 clips): no validation metrics" in caplog.text
    assert "the test split has no clips (train 4, val 0, test 0 clips): `rig evaluate` will refuse" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="model.train"):
        result = train(load_config(None, {**settings, "optim.epochs": 4}), synthetic_dataset, run, resume=True,
                       progress=False)
    assert (result.epochs, result.step) == (4, 4)
    assert "extending the run from 1 to 4 epochs: a new cosine from lr 0.0003 (optim.lr: the schedule had " \
           "reached min_lr 0)" in caplog.text
    # 1 epoch of cosine from 3e-4 (ending at 0), then a new cosine over the 3 added epochs.
    lr = 3e-4
    assert lrs(run) == pytest.approx([lr, lr, lr * (1 + math.cos(math.pi / 3)) / 2,
                                      lr * (1 + math.cos(2 * math.pi / 3)) / 2], rel=1e-4)
    # The newest 3 epoch files, best.pt and last.pt.
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["epoch_0002.pt", "epoch_0003.pt",
                                                                      "epoch_0004.pt"]
    last = read_checkpoint(run / "last.pt")
    assert (run / "best.pt").is_file() and last["epoch"] == 4 and last["config"]["optim"]["epochs"] == 4
    with pytest.raises(ModelInputError, match=r"optim\.epochs 3 is not more than the 4 epochs done"):
        train(load_config(None, {**settings, "optim.epochs": 3}), synthetic_dataset, run, resume=True,
              progress=False)


def test_a_resumed_run_keeps_the_options_its_checkpoint_was_trained_with(tmp_path: Path) -> None:
    config = load_config(None, TINY)
    net = _build(config)
    old = {k: v for k, v in net.model_options.items()
           if k not in ("decoder_activation", "linear_init", "warmup_routing")}
    net.model_options = old  # a checkpoint of before the convention options
    path = save_checkpoint(tmp_path / "last.pt", model=net, optimizer=None, scheduler=None, epoch=1, step=1,
                           config=config.to_dict(), metrics={}, best={})
    rebuilt = _build(config, read_checkpoint(path))
    assert rebuilt.model_options == {**old, "decoder_activation": "none", "linear_init": "torch",
                                     "warmup_routing": "tracking"}
    assert _build(config).model_options["decoder_activation"] == "sigmoid"  # a new run: today's defaults


def test_ctrl_c_saves_where_it_was_and_the_plots(synthetic_dataset: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    before = signal.getsignal(signal.SIGINT)

    def interrupt() -> None:  # after the first epoch's checkpoint, as a person pressing Ctrl-C would
        deadline = time.monotonic() + 60
        while not (run / "last.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    code = main(["train", str(synthetic_dataset), "--out", str(run), "--epochs", "500", *TINY_ARGS])
    err = capsys.readouterr().err
    assert code == 130 and "Traceback" not in err
    line = [t for t in err.splitlines() if t.startswith("rig train: ")]
    assert len(line) == 1 and "interrupted by SIGINT in epoch" in line[0] and "interrupted.pt" in line[0]
    assert "is the resume point: --resume" in line[0]
    ckpt = read_checkpoint(run / "interrupted.pt")
    assert ckpt["interrupted"]["signal"] == "SIGINT" and ckpt["epoch"] >= 1
    assert ckpt["epoch"] >= read_checkpoint(run / "last.pt")["epoch"]
    assert (run / "metrics.png").stat().st_size > 0 and (run / "metrics.csv").is_file()
    assert signal.getsignal(signal.SIGINT) is before  # the handler is the caller's again
