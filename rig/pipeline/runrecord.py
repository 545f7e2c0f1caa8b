"""The manifest's ``run`` record of a ``rig process`` run, and SIGTERM ending a run like Ctrl-C."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from nlos_core.errors import UserError
from rig.package.dataset import MANIFEST, load_manifest, refresh_manifest, write_manifest

log = logging.getLogger(__name__)


@dataclass
class RunRecord:
    """The manifest's ``run``: what a ``rig process`` run was asked to do and how it ended.

    ``{status: running|complete|partial|interrupted, sessions, options, asked: [SESSION/TAKE], excluded, failed:
    [{take, reason}], started_at, ended_at, host, pid}``: "running" is written before any take is worked on, so a
    run killed with -9 leaves "running" with nobody holding the dataset's lock, which ``rig verify`` reports.
    """

    sessions: list[str]
    options: dict[str, Any]
    record: dict[str, Any] = field(default_factory=dict)
    failed: list[dict[str, str]] = field(default_factory=list)

    def start(self, dataset: Path, manifest: dict[str, Any], asked: list[str], excluded: list[dict[str, str]]
              ) -> None:
        last = manifest.get("run") or {}
        if last.get("status") in ("running", "interrupted"):
            log.warning("%s: the last run (started %s by pid %s on %s) did not finish (%s): this one takes over",
                        dataset, last.get("started_at"), last.get("pid"), last.get("host"), last["status"])
        self.record = {"status": "running", "sessions": self.sessions, "options": self.options, "asked": asked,
                       "excluded": excluded, "failed": [], "started_at": _now(), "ended_at": None,
                       "host": socket.gethostname(), "pid": os.getpid()}
        manifest["run"] = self.record
        refresh_manifest(manifest)
        write_manifest(dataset, manifest)

    def end(self, dataset: Path, status: str, reason: str = "") -> None:
        """Write the run's end into the manifest as it is on disk (what the clips in place agree with)."""
        if not self.record:  # refused before it started: the manifest is left as it was
            return
        try:
            manifest = load_manifest(dataset)
            if manifest is None:
                return
            manifest["run"] = {**self.record, "status": status, "failed": self.failed, "ended_at": _now(),
                               **({"reason": reason} if reason else {})}
            write_manifest(dataset, manifest)
        except UserError as exc:  # e.g. the disk is full: the manifest keeps "running", which verify reports
            log.error("%s: could not record how the run ended (%s)", dataset / MANIFEST, exc)
            if status != "interrupted":
                raise


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (a scheduler's stop, `kill`) ends the run like Ctrl-C, so the manifest says it was interrupted."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    before = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)
