"""`rig process --scheduler ADDRESS` on a real Dask LocalCluster of 2 worker processes (tiny simulated sessions).

The worker running one take is killed (SIGKILL, by its pid) mid-take, twice: the take is run again once, then
reported failed (this cluster allows 1 failure; `--local-workers` allows 2), the other takes go on, a session
with a wrong frame rate fails with its session and take named, `rig verify` passes the dataset and a rerun
completes it; the result is byte for byte the dataset a serial run makes. Without dask.distributed the options
give one line naming the extra.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from rig.cli import main
from rig.package.dataset import verify

REPO = Path(__file__).resolve().parents[2]
ARGS = ["--no-report", "--clip-frames", "25"]  # the tiny takes' walk is 67 wall frames: two clips each


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """A client of a LocalCluster of 2 single-thread worker processes; one task per worker at a time, so the
    task a worker is given is the one it runs, and 1 allowed failure (a take's worker killed twice fails it)."""
    distributed = pytest.importorskip("distributed", reason="the cluster extra (pip install -e '.[cluster]')")
    import dask

    with dask.config.set({"distributed.scheduler.allowed-failures": 1,
                          "distributed.scheduler.worker-saturation": 1.0}), \
            distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                     dashboard_address=None) as local, distributed.Client(local) as client:
        yield client


def _session(sim_session: Path, dst: Path, name: str, wall_fps: float | None = None) -> Path:
    """A copy of the simulated session named ``name``, without its results (its stages run on the workers)."""
    shutil.copytree(sim_session, dst, ignore=shutil.ignore_patterns("processed"))
    manifest = yaml.safe_load((dst / "session.yaml").read_text(encoding="utf-8"))
    manifest["name"] = name
    if wall_fps is not None:
        manifest["cameras"]["wall"]["fps"] = wall_fps
    (dst / "session.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False), encoding="utf-8")
    return dst


def _rig(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rig.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})


def _kill_worker_running(client: Any, key_part: str, spare: set[int], timeout_s: float = 60.0) -> int:
    """SIGKILL the worker process running the task whose key holds ``key_part`` (not one of the pids in
    ``spare``: those were killed already), 0.5 s into the task -> its pid."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for address, keys in client.processing().items():
            if any(key_part in str(k) for k in keys):
                # A worker killed a moment ago may still be listed: it does not answer, and is left out.
                pid = client.run(os.getpid, workers=[address], on_error="ignore").get(address)
                if pid is not None and pid not in spare:
                    time.sleep(0.5)  # mid-take: its videos are being decoded
                    os.kill(pid, signal.SIGKILL)
                    return int(pid)
        time.sleep(0.05)
    raise AssertionError(f"no task {key_part!r} ran within {timeout_s} s")


def _dataset(folder: Path) -> tuple[dict[str, Any], dict[str, bytes]]:
    """A dataset's manifest less what differs between any two runs (the run record, the time), and its files."""
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest.pop("run"), manifest.pop("updated_at")
    files = {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
             if p.is_file() and p.name != "manifest.json"}
    return manifest, files


def test_a_killed_worker_fails_only_its_take_and_a_rerun_completes_the_serial_dataset(
        cluster: Any, sim_session: Path, tmp_path: Path) -> None:
    a = _session(sim_session, tmp_path / "a", "a")
    b = _session(sim_session, tmp_path / "b", "b")
    bad = _session(sim_session, tmp_path / "bad", "bad", wall_fps=12.5)
    dataset = tmp_path / "cluster"
    address = cluster.scheduler.address
    run = _rig("process", str(a), str(b), str(bad), "--out", str(dataset), "--scheduler", address, *ARGS)
    first = _kill_worker_running(cluster, "rig-take-a/take01", set())
    _kill_worker_running(cluster, "rig-take-a/take01", {first})  # its rerun, on another (or the new) worker
    out, err = run.communicate(timeout=120)
    assert run.returncode == 1, err
    assert "Traceback" not in out + err
    rows = {line.split()[0]: line for line in out.splitlines() if "/take01 " in line}
    assert "worker process died while running it, 2 time(s)" in rows[f"{a}/take01"]
    assert "2 clip(s)" in rows[f"{b}/take01"]
    assert "failed" in rows[f"{bad}/take01"] and "wall" in rows[f"{bad}/take01"]  # its session and take
    assert "fps" in rows[f"{bad}/take01"]
    problems = verify(dataset)  # b's clips whole; only the run's record says two takes failed
    assert [p.split(": run: ")[1][:29] for p in problems] == ["partial: 2 take(s) failed: a/"], problems
    assert "bad/take01" in problems[0]
    assert not (dataset / ".staging").exists()
    assert [t["session"] for t in json.loads((dataset / "manifest.json").read_text())["takes"]] == ["b"]

    rerun = _rig("process", str(a), str(b), "--out", str(dataset), "--scheduler", address, "-q", *ARGS)
    out, err = rerun.communicate(timeout=120)
    assert rerun.returncode == 0, err
    assert "Traceback" not in out + err
    assert verify(dataset) == []

    serial = tmp_path / "serial"  # the stages are reused: their results are those the workers made
    assert main(["process", "-q", str(a), str(b), "--out", str(serial), *ARGS]) == 0
    manifest, files = _dataset(dataset)
    assert [(c["id"], c["session"]) for c in manifest["clips"]] == [("0000", "a"), ("0001", "a"), ("0002", "b"),
                                                                   ("0003", "b")]
    assert (manifest, files) == _dataset(serial)


def test_without_the_cluster_extra_the_options_name_it(monkeypatch: pytest.MonkeyPatch, sim_session: Path,
                                                       tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # what `import distributed` meets where it is missing
    for option in (["--local-workers", "2"], ["--scheduler", "tcp://127.0.0.1:8786"]):
        out = tmp_path / "d"
        assert main(["process", "-q", str(sim_session), "--out", str(out), *option]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err
        assert f"{option[0]} needs the optional cluster extra" in err and "pip install -e '.[cluster]'" in err
        assert not out.exists()


def test_an_address_with_no_scheduler_is_one_line(sim_session: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    pytest.importorskip("distributed", reason="the cluster extra (pip install -e '.[cluster]')")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    from rig.pipeline import cluster

    before, cluster.CONNECT_S = cluster.CONNECT_S, 2.0
    try:
        assert main(["process", "-q", str(sim_session), "--out", str(tmp_path / "d"),
                     "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    finally:
        cluster.CONNECT_S = before
    err = capsys.readouterr().err
    assert "no Dask scheduler answers there" in err and "Traceback" not in err


def _wait_processing(client: Any, key_part: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if any(key_part in str(k) for keys in client.processing().values() for k in keys):
            return
        time.sleep(0.05)
    raise AssertionError(f"no task {key_part!r} ran within {timeout_s} s")


def test_ctrl_c_on_a_scheduler_of_ones_own_stops_the_client_and_an_immediate_rerun_completes(
        cluster: Any, sim_session: Path, tmp_path: Path) -> None:
    """Ctrl-C while a worker of an external scheduler runs the take: the client stops at once (a running task
    cannot be stopped and runs on, but its staging folder is gone, so it writes nothing into the dataset); a
    rerun straight after, while that task may still run, completes the dataset."""
    c = _session(sim_session, tmp_path / "c", "c")
    dataset = tmp_path / "interrupted"
    args = ["process", str(c), "--out", str(dataset), "--scheduler", cluster.scheduler.address, *ARGS]
    # As a terminal delivers it: a shell starts background jobs with SIGINT ignored, which the child would keep.
    run = subprocess.Popen([sys.executable, "-m", "rig.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_processing(cluster, "rig-take-c/take01")
    time.sleep(0.5)  # mid-take
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=30)
    assert run.returncode == 130, err
    assert err.strip().splitlines()[-1] == "rig process: interrupted" and "Traceback" not in out + err
    assert not (dataset / "real-shot").exists() and not (dataset / ".staging").exists()
    assert any("interrupted" in p for p in verify(dataset))  # the dataset says so, and how to finish it

    rerun = _rig(*args, "-q")
    out, err = rerun.communicate(timeout=120)
    assert rerun.returncode == 0, err
    assert verify(dataset) == [] and not (dataset / ".staging").exists()
    assert len(json.loads((dataset / "manifest.json").read_text())["clips"]) == 2
