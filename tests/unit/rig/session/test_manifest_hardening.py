"""session.yaml values that used to pass: a session name that is a path, a folder name that cannot name the session,
an infinite frame rate. Each is refused at load (so by every command) naming session.yaml and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from nlos_core.errors import ConfigError
from rig.session.check import check_session
from rig.session.manifest import load_session
from tests.conftest import ManifestEditor


@pytest.mark.parametrize("name", ["../../escape", "/abs/escape", "a/b", ".hidden", "two words", ".."])
def test_a_session_name_that_is_not_a_plain_folder_name_is_refused(tiny_session: Path, edit_manifest: ManifestEditor,
                                                                   name: str) -> None:
    edit_manifest(tiny_session, lambda d: d.update(name=name))
    with pytest.raises(ConfigError) as info:
        load_session(tiny_session)
    assert Path(info.value.source) == tiny_session / "session.yaml" and info.value.key == "name"
    assert "no spaces or slashes" in info.value.problem and repr(name) in info.value.problem


def test_rig_check_reports_the_name_naming_session_yaml(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d.update(name="../../escape"))
    report = check_session(tiny_session)
    [problem] = report.errors
    assert problem.file == tiny_session / "session.yaml" and problem.key == "name"
    assert "session.yaml: name: expected a name of letters" in report.format()


def test_without_a_name_the_folder_name_must_be_a_plain_name(tiny_session: Path, edit_manifest: ManifestEditor
                                                             ) -> None:
    edit_manifest(tiny_session, lambda d: d.update(name=""))
    assert load_session(tiny_session).label == "tiny"  # the fallback, where the folder's name is fine
    spaced = tiny_session.rename(tiny_session.with_name("my lab"))
    with pytest.raises(ConfigError) as info:
        load_session(spaced)
    assert info.value.key == "name" and "'my lab'" in info.value.problem
    assert "set `name:` in session.yaml" in info.value.problem
    edit_manifest(spaced, lambda d: d.update(name="my_lab"))
    assert load_session(spaced).label == "my_lab"


@pytest.mark.parametrize(("text", "expected"), [(".inf", "(finite)"), ("1.0e+400", "(finite)"), ("-.inf", "(finite)"),
                                                (".nan", "(finite)"), ("1e400", "expected a number")])
def test_an_infinite_frame_rate_is_refused(tiny_session: Path, text: str, expected: str) -> None:
    # YAML reads .inf and 1.0e+400 as infinity (> 0, so a plain "> 0" check let it through); 1e400 is a string.
    manifest = tiny_session / "session.yaml"
    lines = manifest.read_text(encoding="utf-8").splitlines()
    at = next(i for i, line in enumerate(lines) if line.strip().startswith("fps:"))  # the wall camera's
    lines[at] = lines[at].split("fps:")[0] + f"fps: {text}"
    manifest.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_session(tiny_session)
    assert info.value.key == "cameras.wall.fps" and expected in info.value.problem, info.value.problem


@pytest.mark.parametrize(("folder", "name", "said"), [("my lab", None, "the folder's name (or give --name)"),
                                                      ("lab", "../x", "--name")])
def test_rig_init_refuses_a_name_no_command_would_take(tmp_path: Path, folder: str, name: str | None, said: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    assert main(["init", str(tmp_path / folder), *(["--name", name] if name else [])]) == 2
    err = capsys.readouterr().err
    assert f"{said} {name or folder!r} cannot name a session" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing created
