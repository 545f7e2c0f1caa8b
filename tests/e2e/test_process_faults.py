"""`rig process` when the environment fails: a full disk (a real EFBIG from a file-size limit; a real ENOSPC on a
small tmpfs where the machine lets a test mount one), a read-only or a file ``--out``, a file where
``SESSION/processed`` should be, an OSError no writer caught, and with ``--jobs 2``: a session whose takes fail and
a worker process that dies. Each: one line naming the file, exit non-zero, no traceback, nothing half-written left.

The sessions are hard-linked copies of the processed example (``processed_example``), so every stage is reused:
the writers replace files by renaming, never in place, so the fixture's files are not changed.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from rig.cli import main
from rig.package.dataset import SUBSET, verify

REPO = Path(__file__).resolve().parents[2]
ARGS = ["-q", "--no-report", "--min-markers", "3"]  # the fixture's tracking settings: its stages are reused


def _linked_copy(session: Path, dst: Path, *, name: str | None = None) -> Path:
    """A copy of ``session`` whose files are hard links (cheap); session.yaml is a file of its own (renamed)."""
    shutil.copytree(session, dst, copy_function=os.link)
    if name is not None:
        manifest = yaml.safe_load((dst / "session.yaml").read_text(encoding="utf-8"))
        manifest["name"] = name
        _replace(dst / "session.yaml", yaml.safe_dump(manifest, sort_keys=False))
    return dst


def _replace(path: Path, text: str) -> None:
    """Write ``path`` as a new file: never into a hard link's shared content."""
    path.unlink()
    path.write_text(text, encoding="utf-8")


def _leftovers(dataset: Path) -> list[str]:
    """Staging folders and partial files or folders anywhere in the dataset."""
    return sorted(str(p.relative_to(dataset)) for p in dataset.rglob("*")
                  if p.name == ".staging" or ".partial" in p.name)


def _claimed(dataset: Path) -> list[str]:
    if not (dataset / "manifest.json").is_file():
        return []
    manifest = json.loads((dataset / "manifest.json").read_text())
    return [t["take"] for t in manifest["takes"]] + [c["id"] for c in manifest["clips"]]


_LIMITED = """
import multiprocessing, resource, signal, sys
from rig.cli import main
limit, action = int(sys.argv[1]), sys.argv[2]
# ignored: a write past the limit fails with EFBIG, as on a full disk; default: the process writing it is killed
signal.signal(signal.SIGXFSZ, signal.SIG_IGN if action == "ignore" else signal.SIG_DFL)
multiprocessing.set_start_method("fork")  # workers inherit the signal's disposition (a fresh interpreter ignores it)
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
code = main(sys.argv[3:])
peak_kb = max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
print(f"peak_rss_kb={peak_kb}", file=sys.stderr)
sys.exit(code)
"""


def _rig_limited(limit_bytes: int, sigxfsz: str, *args: str) -> subprocess.CompletedProcess[str]:
    """``rig ARGS`` in a second process whose files cannot grow past ``limit_bytes``; within 10 s and 1 GB."""
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", _LIMITED, str(limit_bytes), sigxfsz, *args], capture_output=True,
                          text=True, cwd=REPO, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert time.monotonic() - start < 10.0
    peak_kb = int(done.stderr.rsplit("peak_rss_kb=", 1)[1].split()[0])
    assert peak_kb < 1024 * 1024, f"{peak_kb} kB"
    return done


@contextlib.contextmanager
def _mounted(target: Path, *options: str) -> Iterator[None]:
    """A tmpfs mounted on ``target`` for the test (root only, where the machine allows it; else the test skips)."""
    target.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a file system needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(target)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["umount", "-l", str(target)], check=False)


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE and EFBIG as on Linux")
def test_a_full_disk_fails_the_take_with_the_file_and_leaves_no_staging(processed_example: tuple[Path, Path],
                                                                         tmp_path: Path) -> None:
    session = _linked_copy(processed_example[0], tmp_path / "example")
    dataset = tmp_path / "ds"
    # 1 MB: every stage is reused (nothing big is written) but the clip's 12 MB video_128.npy does not fit.
    done = _rig_limited(1_000_000, "ignore", "process", str(session), "--out", str(dataset), *ARGS)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stdout + done.stderr
    row = next(line for line in done.stdout.splitlines() if "take01" in line)
    assert "failed" in row and "video_128.npy: cannot be written (File too large)" in row
    assert "1 take(s) failed" in done.stderr
    assert _leftovers(dataset) == [] and _claimed(dataset) == []
    assert not (dataset / SUBSET).exists() or not any((dataset / SUBSET).iterdir())


def test_no_space_left_on_a_small_file_system(processed_example: tuple[Path, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    session = _linked_copy(processed_example[0], tmp_path / "example")
    dataset = tmp_path / "small"
    with _mounted(dataset, "size=4m"):
        assert main(["process", str(session), "--out", str(dataset), *ARGS]) == 1
        out = capsys.readouterr()
        row = next(line for line in out.out.splitlines() if "take01" in line)
        assert "failed" in row and "video_128.npy: cannot be written (No space left on device)" in row
        assert _leftovers(dataset) == [] and _claimed(dataset) == []


def test_a_read_only_out_folder_is_refused_before_any_work(processed_example: tuple[Path, Path], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    dataset = tmp_path / "ro"
    if os.geteuid() == 0:  # root writes into a mode-0o555 folder: a read-only file system refuses root too
        with _mounted(dataset, "ro", "size=64k"):
            assert main(["process", str(processed_example[0]), "--out", str(dataset), *ARGS]) == 2
            assert main(["process", str(processed_example[0]), "--out", str(dataset / "ds"), *ARGS]) == 2
            why = "Read-only file system"
    else:
        dataset.mkdir()
        dataset.chmod(0o555)
        try:
            assert main(["process", str(processed_example[0]), "--out", str(dataset), *ARGS]) == 2
            assert main(["process", str(processed_example[0]), "--out", str(dataset / "ds"), *ARGS]) == 2
        finally:
            dataset.chmod(0o755)
        why = "Permission denied"
    err = capsys.readouterr().err.splitlines()
    assert err == [f"rig process: error: --out {dataset}: cannot be written ({why})",
                   f"rig process: error: --out {dataset / 'ds'}: cannot be written ({why})"]


def test_an_out_that_is_a_file_is_refused_naming_it(processed_example: tuple[Path, Path], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    a_file = tmp_path / "dataset.tar"
    a_file.write_bytes(b"not a folder")
    assert main(["process", str(processed_example[0]), "--out", str(a_file), *ARGS]) == 2
    assert main(["process", str(processed_example[0]), "--out", str(a_file / "ds"), *ARGS]) == 2
    assert main(["process", str(processed_example[0]), "--out", str(tmp_path / "d"), "--work", str(a_file),
                 *ARGS]) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == [f"rig process: error: --out {a_file}: is a file, expected a folder",
                                f"rig process: error: --out {a_file / 'ds'}: {a_file} is a file, expected a folder",
                                f"rig process: error: --work {a_file}: is a file, expected a folder"]
    assert a_file.read_bytes() == b"not a folder" and sorted(p.name for p in tmp_path.iterdir()) == ["dataset.tar"]


def test_a_file_named_processed_in_the_session_is_an_error_naming_it(example_session: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    # Not a read-only session (whose results would go to DATASET/.work): a file in the way is a mistake to fix.
    session = tmp_path / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed"))
    (session / "processed").write_text("notes\n")
    assert main(["process", str(session), "--out", str(tmp_path / "ds"), *ARGS]) == 1
    out = capsys.readouterr()
    row = next(line for line in out.out.splitlines() if line.startswith(f"{session}/*"))
    assert "failed" in row and f"{session / 'processed'}: is a file, expected a folder" in row
    assert main(["track", str(session)]) == 2
    assert capsys.readouterr().err.startswith(f"rig track: error: {session / 'processed'}: is a file")
    assert (session / "processed").read_text() == "notes\n" and not (tmp_path / "ds" / ".work").exists()


def test_a_read_only_session_is_processed_with_its_results_in_the_dataset(
        processed_example: tuple[Path, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    session = _linked_copy(processed_example[0], tmp_path / "example")
    dataset = tmp_path / "ds"
    # Results of an earlier run into this dataset: reused (they record what they were made from, not where).
    shutil.copytree(session / "processed", dataset / ".work" / "example", copy_function=os.link)
    before = sorted(str(p.relative_to(session)) for p in session.rglob("*"))
    if os.geteuid() == 0:  # root writes into a mode-0o555 folder: a read-only bind mount refuses root too
        if subprocess.run(["mount", "--bind", "-o", "ro", str(session), str(session)], capture_output=True
                          ).returncode != 0:
            pytest.skip("cannot mount a read-only bind mount here")
        undo = ["umount", "-l", str(session)]
    else:
        for folder in (session, session / "processed"):
            folder.chmod(0o555)
        undo = ["chmod", "-R", "u+w", str(session)]
    try:
        assert main(["process", str(session), "--out", str(dataset), *ARGS]) == 0
    finally:
        subprocess.run(undo, check=False)
    assert f"{session} is read-only: its per-take results go to {dataset / '.work' / 'example'}" in caplog.text
    assert sorted(str(p.relative_to(session)) for p in session.rglob("*")) == before
    assert _claimed(dataset) == ["take01", "0000"] and verify(dataset) == []


def test_an_os_error_no_writer_caught_is_one_line_and_the_traceback_is_a_debug_log(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture) -> None:
    a_file = tmp_path / "lab"
    a_file.write_text("")
    assert main(["init", str(a_file / "session")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"rig init: error: {a_file / 'session'}") and err.endswith(": Not a directory\n")
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert main(["-vv", "init", str(a_file / "session")]) == 1
    assert "NotADirectoryError" in caplog.text and "Traceback" not in capsys.readouterr().err


def test_jobs_with_a_bad_session_reports_its_takes_and_packages_the_good_one(
        processed_example: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = _linked_copy(processed_example[0], tmp_path / "example")
    bad = _linked_copy(processed_example[0], tmp_path / "lab-b", name="lab-b")
    info = bad / "calibration" / "ceiling_camera_info.yaml"
    _replace(info, "camera_matrix: 5\n")
    dataset = tmp_path / "ds"
    assert main(["process", str(good), str(bad), "--out", str(dataset), "--jobs", "2", *ARGS]) == 1
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    rows = {line.split()[0]: line for line in out.out.splitlines() if "take01" in line}
    assert "1 clip(s)" in rows[f"{good}/take01"]
    assert "failed" in rows[f"{bad}/take01"] and str(info) in rows[f"{bad}/take01"]
    assert _claimed(dataset) == ["take01", "0000"] and _leftovers(dataset) == []
    assert [p.split(": run: ")[1][:30] for p in verify(dataset)] == ["partial: 1 take(s) failed: lab"]


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE and SIGXFSZ as on Linux; fork")
def test_jobs_with_a_worker_that_dies_reports_that_session_failed(processed_example: tuple[Path, Path],
                                                                   tmp_path: Path) -> None:
    good = _linked_copy(processed_example[0], tmp_path / "example")
    bad = _linked_copy(processed_example[0], tmp_path / "lab-b", name="lab-b")
    (bad / "processed" / "take01" / "wall.provenance.json").unlink()  # its wall pass runs again: 71 MB of frames
    dataset = tmp_path / "ds"
    # With SIGXFSZ at its default, the worker writing past 4 MB is killed by the kernel; the parent writes only
    # the good session's 1.6 MB clip.
    done = _rig_limited(4_000_000, "default", "process", str(good), str(bad), "--out", str(dataset), "--jobs", "2",
                        "--clip-frames", "32", *ARGS)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stdout + done.stderr and "BrokenProcessPool" not in done.stdout + done.stderr
    rows = {line.split()[0]: line for line in done.stdout.splitlines() if "take01" in line}
    assert "failed" in rows[f"{bad}/take01"] and "worker process died" in rows[f"{bad}/take01"]
    assert "clip(s)" in rows[f"{good}/take01"] and "failed" not in rows[f"{good}/take01"]
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert {c["session"] for c in manifest["clips"]} == {"example"}
    assert [p.split(": run: ")[1][:30] for p in verify(dataset)] == ["partial: 1 take(s) failed: lab"]
    assert _leftovers(dataset) == []
