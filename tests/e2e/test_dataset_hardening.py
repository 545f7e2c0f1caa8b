"""A dataset under attack and accident: a crafted manifest deletes nothing, a second writer is refused while one
holds the dataset, a killed or stopped run is reported, a tampered clip is packaged again. Real second processes.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from model.data import splits
from model.errors import ModelInputError
from nlos_core.lock import LockBusyError
from rig.cli import main
from rig.package.dataset import SUBSET, verify
from tests.unit.nlos_core.lock_holder import holder

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _copy(dataset: Path, where: Path) -> Path:
    shutil.copytree(dataset, where)
    return where


def _manifest(dataset: Path) -> dict[str, Any]:
    data = json.loads((dataset / "manifest.json").read_text())
    assert isinstance(data, dict)
    return data


def _process(session: Path, out: Path, *extra: str) -> list[str]:
    return ["process", "-q", "--no-report", str(session), "--out", str(out), "--min-markers", "3", *extra]


@pytest.mark.parametrize("crafted", ["../../victim", ""])
def test_a_crafted_clip_id_is_refused_and_nothing_is_deleted(processed_example: tuple[Path, Path], tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str], crafted: str) -> None:
    session, dataset = processed_example
    copy = _copy(dataset, tmp_path / "ds")
    victim = tmp_path / "victim"  # what real-shot/../../victim names
    victim.mkdir()
    (victim / "thesis.tex").write_text("years of work")
    manifest = _manifest(copy)
    manifest["clips"][0]["id"] = crafted
    (copy / "manifest.json").write_text(json.dumps(manifest))
    before = _tree(copy)
    before.pop(".lock", None)
    assert main(_process(session, copy)) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"{copy / 'manifest.json'}: clips[0].id" in err
    assert main(["verify", str(copy)]) == 2
    assert "clips[0].id" in capsys.readouterr().err
    assert (victim / "thesis.tex").read_text() == "years of work"
    after = _tree(copy)
    after.pop(".lock", None)
    assert after == before  # the real clip in real-shot/ too
    with pytest.raises(ModelInputError, match=r"manifest.json: clips\[0\].id"):  # the trainer's reader
        splits(copy) if crafted else splits(_edit_id(copy, "../0000"))


def _edit_id(dataset: Path, cid: str) -> Path:
    manifest = _manifest(dataset)
    manifest["clips"][0]["id"] = cid
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    return dataset


def test_a_second_writer_is_refused_naming_the_first_and_readers_wait_for_it(
        processed_example: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = processed_example
    copy = _copy(dataset, tmp_path / "ds")
    before = (copy / "manifest.json").read_bytes()
    with holder(copy) as first:
        assert main(_process(session, copy)) == 75
        err = capsys.readouterr().err
        assert "Traceback" not in err and str(copy) in err
        assert f"pid {first.pid}" in err and "`rig process lab-b --out ds`" in err and "--wait" in err
        assert (copy / "manifest.json").read_bytes() == before
        assert main(["verify", str(copy)]) == 75
        assert "being written by `rig process lab-b" in capsys.readouterr().err
        with pytest.raises(LockBusyError, match="being written"):
            splits(copy)
        first.send_signal(signal.SIGKILL)  # the first writer crashes: the OS frees the dataset
        first.wait(timeout=10)
    assert main(_process(session, copy)) == 0
    assert _manifest(copy)["run"]["status"] == "complete" and verify(copy) == []


def _start(session: Path, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rig.cli", *_process(session, out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def _wait_running(proc: subprocess.Popen[str], out: Path) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            record = _manifest(out)["run"]
            if record["status"] == "running" and record["pid"] == proc.pid:  # not one an earlier run left
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.02)
    pytest.fail(f"the run never said it was running: {proc.communicate()}")


def test_a_killed_run_is_unfinished_and_a_stopped_one_interrupted(example_session: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed"))  # tracking to do: slow
    out = tmp_path / "ds"
    run = _start(session, out)
    _wait_running(run, out)
    run.send_signal(signal.SIGKILL)
    run.communicate(timeout=20)
    assert main(["verify", str(out)]) == 1
    printed = capsys.readouterr().out
    assert "unfinished" in printed and "lists no clips" in printed
    run = _start(session, out)
    _wait_running(run, out)
    run.send_signal(signal.SIGTERM)  # a scheduler's stop
    _, err = run.communicate(timeout=20)
    assert run.returncode == 130 and "Traceback" not in err and "interrupted" in err
    record = _manifest(out)["run"]
    assert record["status"] == "interrupted" and record["reason"] == "signal SIGTERM"
    assert record["asked"] == ["example/take01"] and record["sessions"] == [str(session)]
    assert main(["verify", str(out)]) == 1
    assert "interrupted (signal SIGTERM)" in capsys.readouterr().out


def test_a_tampered_clip_is_packaged_again(processed_example: tuple[Path, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = processed_example
    copy = _copy(dataset, tmp_path / "ds")
    video = copy / SUBSET / "0000" / "video_128.npy"
    good = video.read_bytes()
    video.write_bytes(good[: len(good) // 2])  # truncated: another size
    assert main(_process(session, copy)) == 0
    assert "0 take(s) already in the dataset" in capsys.readouterr().out
    assert video.read_bytes() == good and verify(copy) == []
    route = copy / SUBSET / "0000" / "route.mat"
    data = bytearray(route.read_bytes())
    data[len(data) // 2] ^= 0xFF  # the same size, the same mtime: only every byte tells
    st = route.stat()
    route.write_bytes(bytes(data))
    os.utime(route, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert main(_process(session, copy)) == 0  # a plain rerun checks sizes only
    assert "1 take(s) already in the dataset" in capsys.readouterr().out
    assert any("route.mat: checksum differs" in p for p in verify(copy))
    assert main(_process(session, copy, "--verify")) == 0
    assert "0 take(s) already in the dataset" in capsys.readouterr().out
    assert verify(copy) == [] and _manifest(copy)["run"]["options"]["verify"] is True
