"""nlos_core.atomic: the one way a finished file is written (temporary name, fsync, rename, fsync of the folder)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from nlos_core.atomic import (
    atomic_path,
    atomic_write,
    commit_partial,
    discard_partial,
    partial_path,
    replace_folder,
)
from nlos_core.errors import MediaError

REPO = Path(__file__).resolve().parents[3]


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_partial_path_is_hidden_beside_and_keeps_the_suffix(tmp_path: Path) -> None:
    assert partial_path(tmp_path / "video_128.npy") == tmp_path / ".video_128.partial.npy"
    assert partial_path(tmp_path / "take.json").suffix == ".json"
    assert partial_path(tmp_path / "README") == tmp_path / ".README.partial"


def test_atomic_write_replaces_the_old_file_and_leaves_nothing_else(tmp_path: Path) -> None:
    path = tmp_path / "out" / "notes.txt"
    atomic_write(path, "first\n")  # the folder is created
    atomic_write(path, "second, ä\n")
    assert path.read_text(encoding="utf-8") == "second, ä\n"
    atomic_write(path, b"\x00\x01bytes")
    assert path.read_bytes() == b"\x00\x01bytes"
    assert _names(path.parent) == ["notes.txt"]


def test_atomic_path_serves_writers_that_infer_the_format_from_the_suffix(tmp_path: Path) -> None:
    path = tmp_path / "video.npy"
    data = np.arange(12, dtype=np.uint8).reshape(3, 4)
    with atomic_path(path) as tmp:
        np.save(tmp, data)  # np.save appends .npy to a name without it: the partial name must keep it
        assert not path.exists()
    np.testing.assert_array_equal(np.load(path), data)
    with atomic_path(tmp_path / "arrays.npz") as tmp:
        np.savez(tmp, a=data)
    assert _names(tmp_path) == ["arrays.npz", "video.npy"]


def test_content_is_complete_after_the_durable_replace(tmp_path: Path) -> None:
    # The writer leaves its data in Python's buffers until close; what lands under the final name is all of it.
    path = tmp_path / "big.bin"
    payload = os.urandom(3 * 1024 * 1024 + 17)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(payload)
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())  # the file is a plain, finished file that can be synced and read back
        assert fh.read() == payload


def test_an_error_inside_keeps_the_old_file_and_removes_the_temporary_one(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    path.write_text("old: 1\n")
    with pytest.raises(RuntimeError, match="writer failed"), atomic_path(path) as tmp:
        tmp.write_text("new: half")
        raise RuntimeError("writer failed")
    assert path.read_text() == "old: 1\n"
    assert _names(tmp_path) == ["config.yaml"]


def test_an_os_error_inside_becomes_a_media_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "plot.png"
    with pytest.raises(MediaError, match=r"plot\.png: cannot be written") as info, atomic_path(path) as tmp:
        tmp.write_bytes(b"half a png")
        raise OSError(28, "No space left on device")
    assert "No space left on device" in str(info.value)
    assert _names(tmp_path) == []


def test_a_read_only_folder_raises_a_media_error_naming_the_path(tmp_path: Path) -> None:
    folder = tmp_path / "locked"
    folder.mkdir()
    (folder / "keep.txt").write_text("kept")
    folder.chmod(0o500)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("running as root: a read-only folder is writable anyway")
        with pytest.raises(MediaError, match=r"locked/keep\.txt: cannot be written \(Permission denied\)"):
            atomic_write(folder / "keep.txt", "replaced")
        assert (folder / "keep.txt").read_text() == "kept"
        assert _names(folder) == ["keep.txt"]
    finally:
        folder.chmod(0o700)


def test_a_path_below_a_file_raises_a_media_error_naming_the_path(tmp_path: Path) -> None:
    # Not a folder (ENOTDIR): fails as root too.
    (tmp_path / "session.yaml").write_text("a file, not a folder")
    target = tmp_path / "session.yaml" / "take.json"
    with pytest.raises(MediaError, match=r"session\.yaml/take\.json: cannot be written"):
        atomic_write(target, "{}")
    with pytest.raises(MediaError, match=r"session\.yaml/plot\.png: cannot be written"), \
            atomic_path(tmp_path / "session.yaml" / "plot.png") as tmp:
        tmp.write_bytes(b"never")
    assert _names(tmp_path) == ["session.yaml"]


def test_a_file_over_the_size_limit_is_a_media_error_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    # A real write error from the kernel (EFBIG under RLIMIT_FSIZE, as a full disk gives ENOSPC), in a child
    # process so that the limit does not touch the test run.
    resource = pytest.importorskip("resource")
    assert resource
    script = textwrap.dedent(f"""
        import resource, signal, sys
        from pathlib import Path
        from nlos_core.atomic import atomic_write
        from nlos_core.errors import MediaError
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        path = Path({str(tmp_path / "track.csv")!r})
        try:
            atomic_write(path, "x" * 100_000)
        except MediaError as exc:
            print(exc)
            sys.exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 3, proc.stderr
    assert "track.csv: cannot be written (File too large)" in proc.stdout and "Traceback" not in proc.stderr
    assert _names(tmp_path) == []


def test_commit_partial_moves_a_streamed_file_into_place(tmp_path: Path) -> None:
    path = tmp_path / "live.csv"
    tmp = partial_path(path)
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write("frame,x\n0,1.5\n")
    commit_partial(tmp, path)
    assert path.read_text() == "frame,x\n0,1.5\n" and _names(tmp_path) == ["live.csv"]
    with pytest.raises(MediaError, match=r"gone\.csv: cannot be written"):
        commit_partial(partial_path(tmp_path / "gone.csv"), tmp_path / "gone.csv")  # nothing was written
    discard_partial(partial_path(path))  # nothing there: no error
    assert _names(tmp_path) == ["live.csv"]


def test_replace_folder_moves_a_finished_folder(tmp_path: Path) -> None:
    src = tmp_path / "out.partial"
    (src / "raw").mkdir(parents=True)
    (src / "raw" / "a.txt").write_text("a")
    replace_folder(src, tmp_path / "out")
    assert (tmp_path / "out" / "raw" / "a.txt").read_text() == "a" and not src.exists()
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    (tmp_path / "again.partial").mkdir()
    with pytest.raises(MediaError, match=r"busy: cannot be moved into place from .*again\.partial"):
        replace_folder(tmp_path / "again.partial", tmp_path / "busy")  # onto a folder that is not empty
