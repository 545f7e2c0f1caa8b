"""nlos_core.config as the one KEY=VALUE syntax and strict loader behind rig simulate, rig record and rig train."""

from __future__ import annotations

from pathlib import Path

import pytest

from nlos_core.config import differences, differing_keys, parse_assignments
from nlos_core.errors import ConfigError, FormatError, UserError


def test_assignments_are_yaml_values_and_exponents_are_numbers() -> None:
    parsed = parse_assignments(["optim.lr=1e-3", "a=2.5E+4", "b=true", "c=[1, 2]", "d=null", "e='1e-3'", "f=x=y"])
    assert parsed == {"optim.lr": 0.001, "a": 25000.0, "b": True, "c": [1, 2], "d": None, "e": "1e-3", "f": "x=y"}
    with pytest.raises(ConfigError, match=r"--set: lr: expected KEY=VALUE"):
        parse_assignments(["lr"])
    with pytest.raises(ConfigError, match=r"--set: optim\.\.lr=1: expected KEY=VALUE with a dotted key"):
        parse_assignments(["optim..lr=1"])


def test_differing_keys_and_differences() -> None:
    a = {"optim": {"lr": 1.0, "epochs": 3}, "model": {"options": {}}}
    b = {"optim": {"lr": 2.0, "epochs": 3}, "model": {"options": {"warmup": 8}}}
    assert differing_keys(a, b) == ["model.options.warmup", "optim.lr"]
    assert differences(a, b) == ["model.options.warmup: (unset) -> 8", "optim.lr: 1.0 -> 2.0"]
    assert differences(b, {"optim": {"lr": 2.0, "epochs": 3}, "model": {"options": {}}}) == [
        "model.options.warmup: 8 -> (unset)"]


def test_model_config_errors_are_config_and_model_errors(tmp_path: Path) -> None:
    from model.config import config_differences, load_config, read_config_file, write_config
    from model.errors import ModelConfigError, ModelInputError

    assert issubclass(ModelConfigError, ConfigError) and issubclass(ModelConfigError, ModelInputError)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("optim:\n  lr: -1.0\n")
    with pytest.raises(ModelConfigError, match=r"train\.yaml: optim\.lr: expected a number > 0") as info:
        load_config(cfg)
    assert isinstance(info.value, ValueError) and isinstance(info.value, UserError)
    assert (info.value.source, info.value.key) == (str(cfg), "optim.lr")
    cfg.write_text("optim: [1, 2\n")
    with pytest.raises(ModelInputError, match=r"train\.yaml: is not valid YAML"):
        load_config(cfg)
    cfg.write_text("# only comments: the defaults\n")
    assert load_config(cfg) == load_config()
    cfg.write_text("optim:\n  lr: 0.001\n  min_lr: 0.01\n")
    with pytest.raises(ModelInputError, match=r"train\.yaml: optim: min_lr: expected a number in \[0, lr"):
        load_config(cfg)
    # model.options stays a free mapping; the saved file loads back to the same config.
    config = load_config(None, {"model.options.warmup": 8, "model.options.hidden": 64, "optim.lr": 0.01})
    assert config.model.options == {"warmup": 8, "hidden": 64}
    write_config(config, tmp_path / "run" / "config.yaml")
    assert read_config_file(tmp_path / "run" / "config.yaml") == config
    assert config_differences(load_config(), config) == ["model.options.hidden", "model.options.warmup", "optim.lr"]


def test_rig_train_set_sits_between_the_config_file_and_the_options(tmp_path: Path) -> None:
    from model.config import TrainConfig
    from model.errors import ModelInputError
    from model.train import config_from_args
    from rig.cli import build_parser

    cfg = tmp_path / "train.yaml"
    cfg.write_text("optim:\n  lr: 0.01\n  epochs: 5\n")

    def config(*argv: str) -> TrainConfig:
        args = build_parser().parse_args(["train", "D", "--out", str(tmp_path / "run"), "--config", str(cfg), *argv])
        return config_from_args(args)

    c = config("--set", "optim.lr=1e-3", "--set", "model.options.warmup=8", "--set", "optim.epochs=7",
               "--epochs", "9")
    assert (c.optim.lr, c.model.options, c.optim.epochs) == (0.001, {"warmup": 8}, 9)
    assert config("--set", "model.options.warmup=8", "--warmup", "2").model.options == {"warmup": 2}
    with pytest.raises(ModelInputError, match=r"--set: optim\.lrr: unknown key"):
        config("--set", "optim.lrr=1")
    with pytest.raises(ModelInputError, match=r"--set: optim\.lr: expected a number, got a string"):
        config("--set", "optim.lr=fast")
    with pytest.raises(ModelInputError, match=r"--set: lr: expected KEY=VALUE"):
        config("--set", "lr")


def test_rig_simulate_set_names_set_and_the_key(tmp_path: Path) -> None:
    from rig.sim.config import build_config

    cfg = build_config("tiny", assignments={"wall.codec": "MJPG", "timing.walk_s": 2.0, "seed": 4})
    assert (cfg.wall.codec, cfg.timing.walk_s, cfg.seed, cfg.ceiling.width_px) == ("MJPG", 2.0, 4, 640)
    with pytest.raises(ConfigError, match=r"^--set: wall\.frame_rate: unknown key"):
        build_config("tiny", assignments={"wall.frame_rate": 30})
    with pytest.raises(ConfigError, match=r"^--set: room_size_m: is a list of 2 items, not a section"):
        build_config("tiny", assignments={"room_size_m.x": 3})
    bad = tmp_path / "sim.yaml"
    bad.write_text("wall:\n  fps: -1\n")
    with pytest.raises(ConfigError, match=r"sim\.yaml: wall\.fps: expected"):  # the file's own mistake names it
        build_config("tiny", bad, assignments={"seed": 1})


def test_rig_record_set_names_set_and_the_key() -> None:
    from rig.cli import build_parser
    from rig.cli.record import _config
    from rig.record.config import RecordConfig

    def config(*argv: str) -> RecordConfig:
        cfg: RecordConfig = _config(build_parser().parse_args(["record", "S", "--take", "t", *argv]))
        return cfg

    c = config("--set", "fsync_every_s=0.5", "--set", "lead_s=3", "--lead-s", "2")
    assert (c.fsync_every_s, c.lead_s) == (0.5, 2.0)
    with pytest.raises(FormatError, match=r"rig record --set: queue_frames: expected a queue of at least 2"):
        config("--set", "queue_frames=1")
    with pytest.raises(FormatError, match=r"rig record --set: nope: unknown key"):
        config("--set", "nope=1")
