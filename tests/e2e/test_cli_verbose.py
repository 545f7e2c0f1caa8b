"""``-v`` works before the subcommand (``rig -v check S``) and after it (``rig check S -v``), counted together."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from rig.cli import build_parser, main


@pytest.fixture
def root_level() -> Iterator[None]:
    """main() sets the root logger's level: put it back for the tests that follow."""
    root = logging.getLogger()
    level = root.level
    yield
    root.setLevel(level)


@pytest.mark.parametrize(("argv", "count"), [
    (["check", "S"], 0),
    (["check", "S", "-v"], 1),
    (["-v", "check", "S"], 1),
    (["-v", "check", "S", "--verbose"], 2),
    (["-v", "calibrate", "room", "-vv", "S", "--intrinsics", "C", "--room-size", "3", "2", "--out", "R"], 3),
])
def test_the_verbose_count_parses_before_and_after_the_subcommand(argv: list[str], count: int) -> None:
    # The last case: a nested subcommand (rig calibrate room) takes it too.
    assert build_parser().parse_args(argv).verbose == count


@pytest.mark.parametrize("argv", [["check", "{session}", "-v"], ["-v", "check", "{session}"]])
def test_rig_check_v_sets_the_log_level(argv: list[str], example_session: Path, root_level: None,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    logging.getLogger().setLevel(logging.WARNING)
    assert main([a.format(session=example_session) for a in argv]) == 0
    assert logging.getLogger().getEffectiveLevel() == logging.INFO
    assert "take01" in capsys.readouterr().out


def test_rig_check_without_v_logs_warnings_only(example_session: Path, root_level: None) -> None:
    logging.getLogger().setLevel(logging.DEBUG)
    assert main(["check", str(example_session)]) == 0
    assert logging.getLogger().getEffectiveLevel() == logging.WARNING
