"""Evaluation of a checkpoint: whole clips, tracking stage only, per-clip metrics, outputs (`rig evaluate` itself:
tests/e2e/test_evaluate_cli.py)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from model import build_model
from model.checkpoint import save_checkpoint
from model.data import load_clip, to_frames
from model.errors import ModelInputError
from model.evaluate import evaluate, resolve_checkpoint, write_outputs
from model.metrics import METRIC_KEYS, clip_metrics
from rig.cli import main

TEST4 = "test: ['0000-0003']\nval: ['0004']\ntrain: ['0005']\n"
# PAC-Net with narrow encoders (ResNet-18 of width 8) and hidden 16: a 3 MB checkpoint instead of 180 MB.
PAC = {"warmup": 4, "hidden": 16, "backbone_width": 8}


def make_checkpoint(path: Path, name: str = "pacnet", **options: object) -> Path:
    """A small untrained model saved in the trainer's checkpoint format (positions spread by a scaled decoder)."""
    torch.manual_seed(5)
    net = build_model(name, **options)
    with torch.no_grad():
        net.decoder[2].weight.mul_(5.0)  # an untrained net's outputs barely move; make them move
    save_checkpoint(path, model=net, optimizer=None, scheduler=None, epoch=3, step=12,
                    config={"data": {"image_size": None}}, metrics={}, best={})
    return path


@pytest.fixture(scope="module")
def pac_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("run") / "best.pt", "pacnet", **PAC)


@pytest.fixture(scope="module")
def split4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("splits") / "split.yaml"
    path.write_text(TEST4, encoding="utf-8")
    return path


def test_metrics_are_those_of_each_whole_clip_alone(pac_ckpt: Path, synthetic_dataset: Path, split4: Path) -> None:
    result = evaluate(pac_ckpt, synthetic_dataset, split_file=split4, batch_size=4)
    assert [r.clip_id for r in result.clips] == ["0000", "0001", "0002", "0003"]
    saved = torch.load(pac_ckpt, weights_only=True)
    assert saved["model"]["options"]["backbone_width"] == 8
    net = build_model("pacnet", **PAC)
    net.load_state_dict(saved["state_dict"])
    net.eval()
    for r in result.clips:
        clip = load_clip(synthetic_dataset / "real-shot" / r.clip_id)
        with torch.no_grad():
            pred = net(to_frames(clip.video)[None])[0].numpy()
        assert pred.shape == (clip.frames - 4, 2) == r.pred.shape
        np.testing.assert_allclose(r.pred, pred, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(r.true, clip.route[4:])  # tracking stage only
        expected = clip_metrics(pred, clip.route[4:], clip.map_size)
        for k in METRIC_KEYS:
            assert r.metrics[k] == pytest.approx(expected[k], rel=1e-4)
    assert result.mean["rms_x"] == pytest.approx(np.mean([r.metrics["rms_x"] for r in result.clips]))
    assert result.mean["rms_x"] > 0.01  # an untrained model is far off: the metric measures something
    assert result.settings["epoch"] == 3 and result.split == "test"


def test_metrics_do_not_depend_on_batch_size(pac_ckpt: Path, synthetic_dataset: Path, split4: Path) -> None:
    one = evaluate(pac_ckpt, synthetic_dataset, split_file=split4, batch_size=1)
    three = evaluate(pac_ckpt, synthetic_dataset, split_file=split4, batch_size=3)
    for a, b in zip(one.clips, three.clips, strict=True):
        for k in METRIC_KEYS:
            assert a.metrics[k] == pytest.approx(b.metrics[k], rel=1e-5, abs=1e-9)
    for k in METRIC_KEYS:
        assert one.mean[k] == pytest.approx(three.mean[k], rel=1e-5, abs=1e-9)


def test_pnet_starts_at_the_true_position(tmp_path: Path, synthetic_dataset: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "pnet.pt", "pnet", hidden=16, backbone="resnet18", backbone_width=8)
    result = evaluate(ckpt, synthetic_dataset)
    (r,) = result.clips
    assert r.pred.shape == r.true.shape == (24, 2)
    np.testing.assert_allclose(r.pred[0], r.true[0], atol=1e-6)
    assert np.abs(r.pred[1:] - r.true[1:]).max() > 1e-3


def test_an_empty_split_is_refused_not_replaced(pac_ckpt: Path, synthetic_dataset: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """An empty test split: `rig evaluate` exits 2 with one line (the split sizes, the --split to pass), writes
    nothing; told which split, it scores that one."""
    split = tmp_path / "split.yaml"
    split.write_text("train: ['0000', '0001']\nval: ['0004']\ntest: []\n", encoding="utf-8")
    with pytest.raises(ModelInputError, match=r"split\.yaml: the test split has no clips \(train 2, val 1, test 0 "
                                              r"clips\); pass --split val or --split train"):
        evaluate(pac_ckpt, synthetic_dataset, split_file=split)
    out = tmp_path / "ev"
    code = main(["evaluate", str(pac_ckpt), str(synthetic_dataset), "--split-file", str(split), "--out", str(out),
                 "-q"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith("rig evaluate: error: ") and "the test split has no clips" in err and not out.exists()
    result = evaluate(pac_ckpt, synthetic_dataset, split="val", split_file=split)
    assert result.split == "val" and [r.clip_id for r in result.clips] == ["0004"] and not result.notes


def test_outputs(pac_ckpt: Path, synthetic_dataset: Path, split4: Path, tmp_path: Path) -> None:
    result = evaluate(pac_ckpt, synthetic_dataset, split_file=split4)
    paths = write_outputs(result, tmp_path / "out")
    with open(paths["csv"], newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["clip"] for r in rows] == ["0000", "0001", "0002", "0003", "mean"]
    assert list(rows[0]) == ["clip", "frames", *METRIC_KEYS]
    for k in METRIC_KEYS:
        assert float(rows[-1][k]) == pytest.approx(np.mean([float(r[k]) for r in rows[:-1]]))
    doc = json.loads(paths["json"].read_text())
    assert doc["model"] == "PAC-Net + Warm-up" and len(doc["clips"]) == 4
    assert doc["settings"]["split"] == "test" and doc["mean"]["rms_x"] == pytest.approx(result.mean["rms_x"])
    table = paths["table"].read_text()
    assert "RMS_x (x1e-2)" in table and "PAC-Net + Warm-up" in table
    with Image.open(paths["plot_00"]) as img:
        assert img.size[0] > 300 and img.size[1] > 300
        pixels = np.asarray(img.convert("RGB"))
    assert pixels.std() > 5  # something was drawn
    npz = np.load(paths["predictions"])
    np.testing.assert_array_equal(npz["pred_0002"], result.clips[2].pred)
    assert not list((tmp_path / "out").glob("*partial*"))


def test_run_folder_means_best(tmp_path: Path, pac_ckpt: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.pt").write_bytes(pac_ckpt.read_bytes())
    assert resolve_checkpoint(run) == run / "best.pt"
