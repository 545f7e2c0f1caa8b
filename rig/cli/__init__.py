"""The ``rig`` command: argument parsing, logging set-up and error-to-exit-code mapping.

Each subcommand is a thin wrapper over one library call that a notebook can make too.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from nlos_core.errors import UserError, os_error_text
from nlos_core.version import package_version
from rig.cli import (
    calibrate,
    cameras,
    evaluate,
    export,
    live,
    markers,
    preview,
    process,
    pulse,
    record,
    sync,
    track,
    train,
    verify,
)

log = logging.getLogger("rig")


# Each module adds its subcommand(s) with ``register(subparsers)``; their work is imported lazily.
_COMMAND_MODULES = (calibrate, markers, track, sync, process, verify, export, train, pulse, cameras, record, evaluate,
                    live, preview)


def _verbose_option() -> argparse.ArgumentParser:
    """The ``-v`` option every subcommand takes too (``rig process ... -v``), as an argparse parent.

    No default: a subcommand's ``-v`` counts are added to those given before it (:class:`_SubCommands`).
    """
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                        help="more log output (-vv for debug)")
    return parent


_VERBOSE = _verbose_option()


class _SubCommands(argparse._SubParsersAction):
    """Subcommands that take ``-v`` after their name too, counted together with a ``-v`` before it."""

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        kwargs["parents"] = [*kwargs.get("parents", ()), _VERBOSE]
        parser: argparse.ArgumentParser = super().add_parser(name, **kwargs)
        return parser

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: str | Sequence[Any] | None, option_string: str | None = None) -> None:
        # argparse copies the subcommand's results over the namespace: a "-v" after the name would replace,
        # not add to, the count of those before it.
        before = getattr(namespace, "verbose", 0)
        if hasattr(namespace, "verbose"):
            delattr(namespace, "verbose")
        super().__call__(parser, namespace, values, option_string)
        namespace.verbose = before + getattr(namespace, "verbose", 0)


class _RigParser(argparse.ArgumentParser):
    """An ArgumentParser whose subcommands (nested ones too, e.g. ``calibrate room``) take ``-v``."""

    def add_subparsers(self, **kwargs: Any) -> Any:
        kwargs.setdefault("action", _SubCommands)
        return super().add_subparsers(**kwargs)


def cmd_init(args: argparse.Namespace) -> int:
    from rig.session.init import init_session

    path = init_session(Path(args.session), name=args.name)
    print(f"wrote {path}: fill in the cameras, then run `rig check {args.session}`")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from rig.session.check import check_session

    # Decoding every video takes minutes on real takes: a bar on stderr, where it is a terminal and not -q.
    report = check_session(Path(args.session), progress=not args.quiet and sys.stderr.isatty())
    print(report.format())
    return 0 if report.ok else 1


def cmd_simulate(args: argparse.Namespace) -> int:
    from nlos_core.config import parse_assignments
    from rig.sim.config import build_config
    from rig.sim.session import simulate_session

    # --set KEY=VALUE first, then the explicit options: an option given wins over a --set of the same key.
    overrides = parse_assignments(args.set or [], "--set")
    given = {"seed": args.seed, "takes": args.takes, "timing.walk_s": args.walk_s}
    overrides.update({key: value for key, value in given.items() if value is not None})
    if args.lossy:
        overrides.update({"wall.codec": "MJPG", "ceiling.codec": "MJPG"})
    cfg = build_config(args.preset, Path(args.config) if args.config else None, assignments=overrides,
                       assignments_source="rig simulate --set")
    result = simulate_session(Path(args.out_dir), cfg, overwrite=args.overwrite, progress=not args.quiet)
    for name, nw, nc in zip(result.takes, result.wall_frames, result.ceiling_frames, strict=True):
        print(f"{name}: {nw} wall frames, {nc} ceiling frames")
    print(f"session written to {result.folder} (ground truth in {result.folder / 'truth'})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _RigParser(
        prog="rig", description="Capture, calibrate, sync and package passive NLOS tracking sessions.")
    parser.add_argument("--version", action="version", version=f"rig {package_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("init", help="write a commented session template to fill in")
    p.add_argument("session", help="new session folder, e.g. capture_sessions/2026-12-12-lab")
    p.add_argument("--name", help="session name (default: the folder name)")
    p.set_defaults(func=cmd_init)

    p = sub.add_parser("check", help="validate a session: manifest, referenced files, videos")
    p.add_argument("session", help="session folder or its session.yaml")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar while the videos are decoded")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("simulate", help="record a simulated session (with ground truth in OUT_DIR/truth)")
    p.add_argument("out_dir", help="folder to write the session into")
    p.add_argument("--preset", default="default", help="default, tiny (for tests) or example (default: default)")
    p.add_argument("--config", help="YAML file of simulator settings (see truth/sim_config.yaml of any output)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override one setting, e.g. --set wall.fps=30 --set ceiling.drop_prob=0.01")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--takes", type=int, help="number of takes (default 1)")
    p.add_argument("--walk-s", type=float, help="seconds between the start and stop pulses")
    p.add_argument("--lossy", action="store_true", help="record both cameras as MJPG, like a camera's own card")
    p.add_argument("--overwrite", action="store_true", help="replace OUT_DIR if it exists")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_simulate)

    for module in _COMMAND_MODULES:
        module.register(sub)
    return parser


def _configure_logging(verbose: int) -> None:
    """WARNING, INFO with -v, DEBUG with -vv; the level is set even where logging had handlers already."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)  # basicConfig does nothing when a handler exists (e.g. under pytest)
    if not verbose:
        # OpenCV's own warnings (e.g. "can't open camera by index") repeat what our errors say, naming the
        # device. OpenCV reads this variable when first imported (after this line); a user's own value stays.
        os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rig`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose)
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return func(args)
    except UserError as exc:
        print(f"rig {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        # The environment, not a bug (a full disk, no permission, a file where a folder should be) that no writer
        # turned into a UserError: one line naming the file; the traceback only with -vv.
        log.debug("%s", type(exc).__name__, exc_info=exc)
        print(f"rig {args.command}: error: {os_error_text(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"rig {args.command}: interrupted", file=sys.stderr)
        return 130

