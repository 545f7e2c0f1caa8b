"""File digests: every byte counts, the per-file memory is keyed so a swapped file is always hashed afresh."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest

from nlos_core.digest import cache_file, data_digest, file_digest, source_digest
from nlos_core.errors import MediaError


def test_digest_is_the_sha256_of_every_byte(tmp_path: Path, rng: object) -> None:
    data = os.urandom(3 * (1 << 20) + 17)  # more than one read block
    path = tmp_path / "a.bin"
    path.write_bytes(data)
    assert file_digest(path) == "sha256:" + hashlib.sha256(data).hexdigest()
    # One byte in the middle changed, size and mtime kept: a different digest.
    st = path.stat()
    changed = bytearray(data)
    changed[len(data) // 2] ^= 1
    path.write_bytes(bytes(changed))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert file_digest(path) == "sha256:" + hashlib.sha256(bytes(changed)).hexdigest()


def test_a_copy_with_the_old_mtime_is_hashed_afresh(tmp_path: Path) -> None:
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"first video")
    b.write_bytes(b"other video")
    first = file_digest(a)
    assert cache_file().is_file()  # remembered
    st = a.stat()
    shutil.copyfile(b, a)  # cp -p / rsync -a / tar x: content replaced, mtime restored
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert file_digest(a) == file_digest(b) != first


def test_the_memory_is_used_for_an_unchanged_file(tmp_path: Path) -> None:
    import sqlite3

    path = tmp_path / "a.bin"
    path.write_bytes(b"x" * 1000)
    digest = file_digest(path)
    # Plant a different digest for the same stat key: the memory is trusted while the file is unchanged...
    con = sqlite3.connect(cache_file())
    with con:
        con.execute("UPDATE digests SET sha256 = ? WHERE path = ?", ("0" * 64, str(path.resolve())))
    con.close()
    assert file_digest(path) == "sha256:" + "0" * 64
    # ...and ignored as soon as the file is rewritten (new ctime).
    path.write_bytes(b"x" * 1000)
    assert file_digest(path) == digest


def test_an_unusable_memory_still_gives_digests(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    monkeypatch.setenv("NLOS_RIG_CACHE", str(blocker))
    path = tmp_path / "a.bin"
    path.write_bytes(b"abc")
    assert file_digest(path) == "sha256:" + hashlib.sha256(b"abc").hexdigest()


def test_missing_file_is_a_user_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(MediaError, match=r"nope\.bin"):
        file_digest(tmp_path / "nope.bin")


def test_settings_digest_ignores_key_order_and_code_digest_follows_the_source() -> None:
    assert data_digest({"a": 1, "b": [1, 2]}) == data_digest({"b": [1, 2], "a": 1})
    assert data_digest({"a": 1}) != data_digest({"a": 2})
    assert source_digest(("nlos_core.digest",)) == source_digest(("nlos_core.digest",))
    assert source_digest(("nlos_core.digest",)) != source_digest(("nlos_core.errors",))


def _remembered(cache: Path) -> set[str]:
    import sqlite3
    from contextlib import closing

    with closing(sqlite3.connect(cache)) as con:
        return {row[0] for row in con.execute("SELECT path FROM digests")}


def test_the_memory_follows_its_folder_and_a_forked_child_opens_its_own(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The connection is kept for the process: a new $NLOS_RIG_CACHE is used at once, and a forked worker (--jobs)
    remembers through a connection of its own, which the parent reads and goes on using its own."""
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"abc")
    b.write_bytes(b"def")
    for name in ("one", "two"):
        monkeypatch.setenv("NLOS_RIG_CACHE", str(tmp_path / name))
        assert file_digest(a) == "sha256:" + hashlib.sha256(b"abc").hexdigest()
        assert _remembered(cache_file()) == {str(a.resolve())}
    pid = os.fork()
    if pid == 0:  # the child: any failure is its exit status
        code = 1
        try:
            code = 0 if file_digest(b) == "sha256:" + hashlib.sha256(b"def").hexdigest() else 2
        finally:
            os._exit(code)
    assert os.waitpid(pid, 0)[1] == 0
    assert _remembered(cache_file()) == {str(a.resolve()), str(b.resolve())}
    a.write_bytes(b"abcd")
    assert file_digest(a) == "sha256:" + hashlib.sha256(b"abcd").hexdigest()
