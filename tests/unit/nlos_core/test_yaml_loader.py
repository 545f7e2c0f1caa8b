"""The one YAML loader (nlos_core.config.parse_yaml / read_yaml): refuses aliases, duplicate keys, > 1 MiB documents,
and no other YAML parsing call exists in the project's source."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from nlos_core.config import MAX_YAML_BYTES, parse_assignments, parse_yaml, read_yaml, yaml_text
from nlos_core.errors import ConfigError, FormatError

REPO = Path(__file__).resolve().parents[3]


def billion_laughs(levels: int = 9) -> str:
    """A camera_info whose camera_matrix.data is 9**levels items when aliases are expanded (< 1 kB of text)."""
    lines = ["image_width: 800", "image_height: 600", "l0: &l0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    lines += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, levels)]
    lines.append(f"camera_matrix: {{rows: 3, cols: 3, data: *l{levels - 1}}}")
    return "\n".join(lines) + "\n"


def test_aliases_are_refused_fast_with_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "camera_info.yaml"
    path.write_text(billion_laughs())
    start = time.perf_counter()
    with pytest.raises(FormatError) as err:
        read_yaml(path)
    assert time.perf_counter() - start < 1.0
    assert str(path) in str(err.value) and "line 3" in str(err.value) and "anchor (&l0)" in str(err.value)
    with pytest.raises(FormatError, match=r"f.yaml: line 2: an alias \(\*x\)"):
        parse_yaml("a: 1\nb: *x\n", "f.yaml")  # an alias without its anchor is refused too, not a ComposerError


@pytest.mark.parametrize(("text", "line", "key"), [
    ("fps: 25\nname: a\nfps: 12.5\n", 3, "'fps'"),
    ("cameras:\n  wall:\n    fps: 25\n    fps: 12.5\n", 4, "'fps'"),
    ("{a: 1, b: 2, a: 3}\n", 1, "'a'"),
    ("1: x\n0x1: y\n", 2, "1"),  # the same key in two spellings
])
def test_duplicate_keys_name_the_key_and_its_line(text: str, line: int, key: str) -> None:
    with pytest.raises(FormatError) as err:
        parse_yaml(text, "session.yaml")
    assert str(err.value).startswith(f"session.yaml: line {line}: duplicate key {key} (first given at line")


def test_documents_over_one_mib_are_refused_without_reading_them_whole(tmp_path: Path) -> None:
    path = tmp_path / "big.yaml"
    path.write_text("a: 1\n" + "#" * MAX_YAML_BYTES + "\n")
    with pytest.raises(FormatError, match=r"big.yaml: is larger than the 1048576 bytes \(1 MiB\)"):
        read_yaml(path)
    with pytest.raises(FormatError, match="more than the 1048576 bytes"):
        parse_yaml("#" * (MAX_YAML_BYTES + 1), "text")
    path.write_text("a: 1\n" + "#" * (MAX_YAML_BYTES - 10) + "\n")
    assert read_yaml(path) == {"a": 1}


def test_binary_deep_and_ordinary_documents(tmp_path: Path) -> None:
    path = tmp_path / "bin.yaml"
    path.write_bytes(b"a: \xff\xfe\x00\x01\n")
    with pytest.raises(FormatError, match=r"bin\.yaml: cannot be read as UTF-8 text"):
        read_yaml(path)
    with pytest.raises(FormatError, match="nested too deeply"):
        parse_yaml("a: " + "[" * 3000 + "]" * 3000, "deep.yaml")
    with pytest.raises(FormatError, match=r"bad.yaml: is not valid YAML at line 2, column"):
        parse_yaml("a: [1, 2\nb: 3\n", "bad.yaml")
    assert parse_yaml("a: {b: [1, 2.5, null]}\n<<: {c: 1}\n", "ok.yaml") == {"a": {"b": [1, 2.5, None]}, "c": 1}
    assert parse_yaml("# only a comment\n", "empty.yaml") is None


def test_what_the_project_writes_reads_back() -> None:
    shared = [1, 2]
    text = yaml_text({"a": shared, "b": shared})  # one list twice: written out twice, not as &id001 / *id001
    assert "&" not in text and parse_yaml(text, "w.yaml") == {"a": [1, 2], "b": [1, 2]}


def test_set_values_go_through_the_same_loader() -> None:
    assert parse_assignments(["a.b=[1, 2]", "c=1e-3"]) == {"a.b": [1, 2], "c": 1e-3}
    with pytest.raises(ConfigError, match=r"--set: a: the value '\{x: 1, x: 2\}' line 1: duplicate key 'x'"):
        parse_assignments(["a={x: 1, x: 2}"])


_YAML_PARSE = re.compile(r"\byaml\.(safe_|full_|unsafe_)?load(_all)?\b|\bFileStorage\b|\bLoader\s*=")


def test_no_other_yaml_parser_in_the_source_tree() -> None:
    """Every YAML the project reads goes through nlos_core.config.parse_yaml (the strict loader)."""
    offenders = []
    for path in sorted(REPO.rglob("*.py")):
        rel = path.relative_to(REPO)
        if rel.parts[0] in ("tests", ".git") or rel == Path("nlos_core/config.py") or "site-packages" in rel.parts:
            continue
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if _YAML_PARSE.search(line):
                offenders.append(f"{rel}:{lineno}: {line.strip()}")
    assert not offenders, "YAML read outside nlos_core.config.parse_yaml:\n" + "\n".join(offenders)
    source = (REPO / "nlos_core" / "config.py").read_text(encoding="utf-8")
    loader_lines = [line.strip() for line in source.splitlines() if _YAML_PARSE.search(line)]
    assert loader_lines == ["return yaml.load(text, Loader=StrictLoader)  # StrictLoader is a SafeLoader"]


def test_a_text_is_parsed_once_and_each_caller_gets_its_own_copy(monkeypatch: pytest.MonkeyPatch) -> None:
    """A session's files are read for every take: a text parsed before is not parsed again, and a caller changing
    what it got changes nothing for the next (lists, mappings and sets are its own)."""
    import uuid

    import nlos_core.config as config

    parsed: list[str] = []
    real = config._parse
    monkeypatch.setattr(config, "_parse", lambda text, source: parsed.append(str(source)) or real(text, source))
    text = f"# {uuid.uuid4()}\ncameras:\n  wall: {{fps: 25, crop: [1, 2, 3]}}\nnames: !!set {{a, b}}\n"
    first = parse_yaml(text, "a.yaml")
    first["cameras"]["wall"]["crop"].append(4)
    first["names"].add("c")
    first["cameras"]["ceiling"] = {}
    assert parse_yaml(text, "b.yaml") == {"cameras": {"wall": {"fps": 25, "crop": [1, 2, 3]}}, "names": {"a", "b"}}
    assert parsed == ["a.yaml"]
    # A refused text is parsed (and refused, naming its own file) every time.
    bad = f"# {uuid.uuid4()}\nfps: 25\nfps: 12.5\n"
    for name in ("x.yaml", "y.yaml"):
        with pytest.raises(FormatError, match=rf"{name}: line 3: duplicate key 'fps'"):
            parse_yaml(bad, name)
    # At most PARSED_KEEP texts are kept, the least recently used dropped first.
    others = [f"# {uuid.uuid4()}\nk: {i}\n" for i in range(config.PARSED_KEEP)]
    for other in others:
        parse_yaml(other, "other.yaml")
    parsed.clear()
    parse_yaml(text, "c.yaml")
    parse_yaml(others[-1], "d.yaml")
    assert parsed == ["c.yaml"]
