"""The trainer: the same options as `rig train`, resume = uninterrupted, the checkpoint format, backbone weights.

Runs of `rig train` and of torchrun + gloo are in tests/e2e/test_train_cli.py."""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

from model import build_model
from model.checkpoint import FORMAT, load_model, read_checkpoint
from model.config import load_config
from model.errors import ModelInputError
from model.train import add_train_arguments, config_from_args, train
from rig.cli import build_parser

# Narrow encoders (ResNet-18 of width 8: 8-64 channels instead of 64-512) and hidden 16 keep the steps fast and
# the checkpoints small (about 1 MB instead of 270 MB); what the tests check does not depend on the width.
NARROW: dict[str, int] = {"hidden": 16, "backbone_width": 8}
# One optimizer step per epoch on the four training clips; PAC-Net without warm-up (one PAC-Cell) at 16 px.
TINY: dict[str, Any] = {"data.window": 8, "data.image_size": 16, "data.workers": 0, "optim.batch_size": 4,
                        "optim.epochs": 2, "model.options.warmup": 0, "run.device": "cpu", "run.val_batch_size": 1,
                        **{f"model.options.{k}": v for k, v in NARROW.items()}}


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_rig_train_and_model_train_take_the_same_options() -> None:
    ours = argparse.ArgumentParser()
    add_train_arguments(ours)
    rig_train = build_parser()._subparsers._group_actions[0].choices["train"]  # type: ignore[union-attr,index]
    def options(p: argparse.ArgumentParser) -> set[str]:
        return {s for a in p._actions for s in a.option_strings}
    assert options(ours) | {"-v", "--verbose"} == options(rig_train)  # every rig subcommand takes -v


def test_resume_continues_at_the_next_epoch_like_an_uninterrupted_run(synthetic_dataset: Path,
                                                                       tmp_path: Path) -> None:
    config = load_config(None, TINY)
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    full = train(config, synthetic_dataset, straight, progress=False)
    part = train(config, synthetic_dataset, stopped, progress=False, until_epoch=1)  # as if killed after epoch 1
    assert (part.epochs, part.step) == (1, 1)
    after_one = read_checkpoint(stopped / "last.pt")
    assert (after_one["epoch"], after_one["step"]) == (1, 1)
    resumed = train(config, synthetic_dataset, stopped, progress=False, resume=True)
    assert (resumed.epochs, resumed.step) == (full.epochs, full.step) == (2, 2)
    assert [h["epoch"] for h in resumed.history] == [1, 2]
    a, b = read_checkpoint(straight / "last.pt"), read_checkpoint(stopped / "last.pt")
    assert (b["epoch"], b["step"]) == (2, 2)
    for k, v in a["state_dict"].items():
        assert torch.allclose(v.float(), b["state_dict"][k].float(), atol=1e-6), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k]["step"] == sb[k]["step"]
        assert torch.allclose(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"], atol=1e-9)
    assert a["scheduler"] == b["scheduler"] and a["best"] == b["best"]
    assert [r["train_loss"] for r in rows(straight)] == [r["train_loss"] for r in rows(stopped)]
    assert [r["epoch"] for r in rows(stopped)] == ["1", "2"]
    assert sorted(p.name for p in (stopped / "checkpoints").iterdir()) == ["epoch_0001.pt", "epoch_0002.pt"]
    assert not list(stopped.rglob("*partial*"))
    # The checkpoint format: keys, splits, model rebuilt strictly, per-clip validation metrics.
    assert a["format"] == FORMAT and a["model"]["name"] == "pacnet" and a["model"]["options"]["warmup"] == 0
    assert a["model"]["options"]["backbone_width"] == 8 and (straight / "last.pt").stat().st_size < 1e7  # not 270 MB
    assert a["dataset"]["splits"]["val"] == ["0004"] and a["best"]["metric"] == "val_rms_x"
    assert {"python", "numpy", "torch"} <= set(a["rng"]) and a["software"]["torch"] == str(torch.__version__)
    net, ckpt = load_model(straight / "best.pt")
    assert ckpt["epoch"] == a["best"]["epoch"] and not net.training
    # `rig train --resume` without --config takes RUN/config.yaml; options given still override it.
    args = build_parser().parse_args(["train", str(synthetic_dataset), "--out", str(straight), "--resume"])
    assert config_from_args(args) == config
    args = build_parser().parse_args(["train", str(synthetic_dataset), "--out", str(straight), "--resume",
                                      "--workers", "2"])
    assert config_from_args(args).data.workers == 2
    # Refusals: overwriting a run, resuming with other settings, resuming nothing.
    with pytest.raises(ModelInputError, match="holds a run already"):
        train(config, synthetic_dataset, straight, progress=False)
    changed = load_config(None, {**TINY, "optim.lr": 1e-2})
    with pytest.raises(ModelInputError, match=r"other settings \(optim\.lr\)"):
        train(changed, synthetic_dataset, straight, progress=False, resume=True)
    moved = tmp_path / "moved"  # the same clips with another split
    shutil.copytree(synthetic_dataset, moved)
    manifest = json.loads((moved / "manifest.json").read_text())
    manifest["clips"][3]["split"] = "val"
    (moved / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelInputError, match="differ from those the run"):
        train(config, moved, straight, progress=False, resume=True)
    with pytest.raises(ModelInputError, match="nothing to resume"):
        train(config, synthetic_dataset, tmp_path / "empty", progress=False, resume=True)


def test_checkpoint_loader_refuses_other_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_model(tmp_path / "none.pt")
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(ModelInputError, match="not a checkpoint of this project"):
        load_model(text)
    bare = tmp_path / "bare.pt"
    torch.save({"conv1.weight": torch.zeros(2)}, bare)
    with pytest.raises(ModelInputError, match="no 'format' key"):
        load_model(bare)
    future = tmp_path / "future.pt"
    torch.save({"format": "nlos-rig-checkpoint/9"}, future)
    with pytest.raises(ModelInputError, match="format 'nlos-rig-checkpoint/9' is not supported"):
        load_model(future)


def test_backbone_weights_load_into_every_encoder(tmp_path: Path) -> None:
    from model import resnet18
    from model.train import _load_backbones

    source = resnet18(num_outputs=1000)  # an ImageNet-shaped torchvision state dict
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    config = load_config(None, {"model.options.warmup": 0, "model.backbone_weights": str(path)})
    torch.manual_seed(0)
    net = build_model(config.model.name, **config.model.options)
    assert _load_backbones(net, path) == 2  # the P- and C-encoders of the tracking PAC-Cell
    for name, value in source.state_dict().items():
        if not name.startswith("fc."):
            assert torch.equal(net.state_dict()[f"tracking_cell.c_encoder.{name}"], value)
            assert torch.equal(net.state_dict()[f"tracking_cell.p_encoder.{name}"], value)
    with pytest.raises(ModelInputError, match="backbone weights file not found"):
        _load_backbones(net, tmp_path / "none.pth")
