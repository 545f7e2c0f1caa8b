"""``rig evaluate RUN DATASET``: results written, and user errors as messages with exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from model import build_model
from rig.cli import main
from tests.unit.model.test_evaluate import PAC, make_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def pac_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("run") / "best.pt", "pacnet", **PAC)


def test_cli_writes_results(pac_ckpt: Path, synthetic_dataset: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["evaluate", str(pac_ckpt.parent), str(synthetic_dataset), "--out", str(tmp_path / "ev"), "-q"])
    out = capsys.readouterr().out
    assert code == 0
    assert "PAC-Net + Warm-up" in out and "RMS_x" in out
    assert (tmp_path / "ev" / "metrics.csv").is_file() and (tmp_path / "ev" / "trajectories_00.png").is_file()


def test_cli_user_errors(pac_ckpt: Path, synthetic_dataset: Path, tmp_path: Path,
                         capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.pt"
    assert main(["evaluate", str(missing), str(synthetic_dataset), "-q"]) == 2
    err = capsys.readouterr().err
    assert "nope.pt" in err and "not found" in err and "Traceback" not in err

    empty = tmp_path / "empty"
    (empty / "real-shot").mkdir(parents=True)
    assert main(["evaluate", str(pac_ckpt), str(empty), "-q"]) == 2
    assert "no clip folders" in capsys.readouterr().err

    wrong = tmp_path / "wrong.pt"
    wrong.write_text("not a checkpoint\n")
    assert main(["evaluate", str(wrong), str(synthetic_dataset), "-q"]) == 2
    assert "wrong.pt" in capsys.readouterr().err

    bare = tmp_path / "bare.pt"
    torch.save(build_model("pacnet", **PAC).state_dict(), bare)
    assert main(["evaluate", str(bare), str(synthetic_dataset), "-q"]) == 2
    assert "bare state dict" in capsys.readouterr().err

    assert main(["evaluate", str(pac_ckpt), str(synthetic_dataset), "--device", "gpu7", "-q"]) == 2
    assert "device" in capsys.readouterr().err


def test_a_dataset_being_written_is_refused_or_waited_for(pac_ckpt: Path, synthetic_dataset: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from tests.unit.nlos_core.lock_holder import holder

    with holder(synthetic_dataset, hold_s=60):  # a `rig process` writing it, in another process
        assert main(["evaluate", str(pac_ckpt), str(synthetic_dataset), "--out", str(tmp_path / "a"), "-q"]) == 75
        err = capsys.readouterr().err
        assert "being written by `rig process lab-b" in err and "--wait SECONDS" in err and "Traceback" not in err
    with holder(synthetic_dataset, hold_s=1.0):  # a run that ends a second from now
        assert main(["evaluate", str(pac_ckpt), str(synthetic_dataset), "--out", str(tmp_path / "b"), "-q",
                     "--wait", "30"]) == 0
    assert (tmp_path / "b" / "metrics.csv").is_file()
