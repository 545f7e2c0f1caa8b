"""The one take loop: a session's takes, each brought up to date stage by stage; a failure is described, not raised.

``rig track SESSION`` and ``rig sync SESSION`` run it on their stages; ``rig process`` on all of them.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from nlos_core.errors import ConfigError, MediaError, UserError, os_error_text
from nlos_core.waiting import result_of
from rig.groundtruth.track import TrackConfig
from rig.media.video import compute_threads_beside_decode, decodes_stopped_on_error
from rig.package.take import PackageConfig
from rig.pipeline.stages import (
    Stage,
    ceiling_signal_stage,
    ceiling_stage,
    check_video_fps,
    ensure,
    sync_stage,
    wall_stage,
)
from rig.session.layout import SessionLayout, TakePaths, session_layout
from rig.session.manifest import Session, Take, load_session

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TakeRef:
    """One take of one session, as the loop meets it."""

    session: Session
    take: Take
    layout: SessionLayout

    @property
    def label(self) -> str:
        return f"{self.layout.session}/{self.take.name}"

    @property
    def paths(self) -> TakePaths:
        return self.layout.take(self.take.name)


@dataclass
class TakeOutcome:
    """What happened to one take: its status is ``ok``, ``failed`` or ``excluded``."""

    session: str
    take: str
    status: str = "ok"
    reason: str = ""
    notes: list[str] = field(default_factory=list)
    clips: int | None = None
    diagnostic: Path | None = None
    paths: TakePaths | None = None  # where the take's results are (None for a session that could not be read)


def session_takes(session: Path, *, takes: Sequence[str] | None = None, work: Path | None = None,
                  dataset: Path | None = None) -> list[TakeRef]:
    """A session's takes (or those named) with the folder their results go to."""
    sess = load_session(Path(session))  # refuses a name (or folder-name fallback) that cannot name a folder
    name = sess.label
    known = [t.name for t in sess.takes]
    unknown = sorted(set(takes or []) - set(known))
    if unknown:
        raise ConfigError(sess.manifest, "takes", f"no take called {unknown[0]!r} (takes: {', '.join(known)})")
    layout = session_layout(Path(session), name, work=work, dataset=dataset)
    return [TakeRef(sess, t, layout) for t in sess.takes if not takes or t.name in takes]


_STAGE_CAMERAS = {"ceiling": ("ceiling",), "ceiling_signal": ("ceiling",), "wall": ("wall",),
                  "sync": ("wall", "ceiling")}
"""The cameras whose manifest settings (the frame rate) each stage's results depend on."""


def _diagnostic(ref: TakeRef, stage: str) -> Path | None:
    """After a failure: a plot a person can look at (the pulse signals, or the tracking coverage)."""
    from rig.package.diagnostics import signal_plot, track_coverage_plot

    try:
        if stage == "ceiling" and ref.paths.track_csv.is_file():
            return track_coverage_plot(ref.paths.track_csv, ref.paths.folder / "failed_track.png")
        if stage in ("sync", "wall", "ceiling"):
            return signal_plot({cam: path for cam, path in (("wall", ref.paths.wall_signal),
                                                           ("ceiling", ref.paths.ceiling_signal)) if path.is_file()},
                               ref.paths.folder / "failed_signals.png", title=ref.label)
    except (UserError, OSError, ValueError) as exc:
        log.debug("no diagnostic plot for %s: %s", ref.label, exc)
    return None


def prepare_take(ref: TakeRef, *, track_config: TrackConfig, size_px: int, progress: bool = False,
                 stages: Sequence[str] = ("ceiling", "wall", "sync"), plot: bool = True,
                 max_drift_ppm: float = 1000.0, raise_errors: bool = False, allow_truncated: bool = False,
                 high_precision: bool = False) -> TakeOutcome:
    """Bring a take's cached stages up to date -> its outcome (a failure is caught and described, not raised).

    ``size_px`` and ``high_precision`` are the packaging's (:class:`~rig.package.take.PackageConfig`): the wall
    pass keeps the frames as its clips store them."""
    # The passes run side by side in threads of their own while FFmpeg decodes in its own: the compute pools keep to
    # one thread each for this take (see rig.media.video.compute_threads_beside_decode).
    with compute_threads_beside_decode():
        return _prepare_take(ref, track_config, size_px, progress, stages, plot, max_drift_ppm, raise_errors,
                             allow_truncated, high_precision)


def _prepare_take(ref: TakeRef, track_config: TrackConfig, size_px: int, progress: bool, stages: Sequence[str],
                  plot: bool, max_drift_ppm: float, raise_errors: bool, allow_truncated: bool, high_precision: bool
                  ) -> TakeOutcome:
    out = TakeOutcome(str(ref.layout.session), ref.take.name, paths=ref.paths)
    context = f"{ref.label}: "
    builders: dict[str, Callable[[], Stage]] = {
        "ceiling": lambda: ceiling_stage(ref.session, ref.take, ref.paths, track_config, progress=progress,
                                         plot=plot, allow_truncated=allow_truncated),
        "ceiling_signal": lambda: ceiling_signal_stage(ref.session, ref.take, ref.paths, progress=progress),
        "wall": lambda: wall_stage(ref.session, ref.take, ref.paths, size_px, high_precision=high_precision,
                                   progress=progress),
        "sync": lambda: sync_stage(ref.session, ref.take, ref.paths, max_drift_ppm=max_drift_ppm, plot=plot),
    }
    # The manifest's frame rates are checked against the videos first: cheap (headers only), and a mismatch
    # would fail the take after minutes of decoding or, for the ceiling, not at all.
    for cam in sorted({cam for name in stages for cam in _STAGE_CAMERAS[name]}, reverse=True):
        try:
            check_video_fps(ref.session, ref.take, cam)
        except UserError as exc:
            if raise_errors:
                raise
            out.status, out.reason = "failed", f"{cam} video: {exc}"
            return out

    def attempt(name: str) -> str | UserError | None:
        try:
            return ensure(builders[name](), context=context)
        except UserError as exc:
            return exc
        except OSError as exc:  # the environment (a full disk, a file gone), named like the writers' own errors
            where = "" if exc.filename else f"{ref.paths.folder}: "
            return MediaError(where + os_error_text(exc))

    # The passes over the two videos are independent: they run side by side (decoding, OpenCV and hashing let
    # go of the GIL), then sync, which needs both.
    passes = [name for name in stages if name != "sync"]
    # On Ctrl-C or SIGTERM (raised in this thread only) the passes' decodes stop at their next frame, so that the
    # pool's shutdown does not wait for them to decode to the end of their videos.
    running: dict[str, Future[str | UserError | None]] = {}

    def attempt_pass(name: str) -> str | UserError | None:
        why = attempt(name)
        ceiling = running.get("ceiling")
        if plot and name == "wall" and ceiling is not None and not ceiling.done():
            # The ceiling pass is still decoding, so it is tracking and will plot (and the sync after it): matplotlib
            # is imported here, beside its decode, rather than in the serial tail after it (about 0.4 CPU s).
            _import_plotting()
        return why

    with ThreadPoolExecutor(max_workers=max(len(passes), 1)) as pool, decodes_stopped_on_error() as ctx:
        running.update((name, pool.submit(ctx.copy().run, attempt_pass, name)) for name in passes)
        results = {name: result_of(running[name]) for name in passes}
    if "sync" in stages and not any(isinstance(r, UserError) for r in results.values()):
        results["sync"] = attempt("sync")
    for name in stages:
        if name not in results:
            continue
        why = results[name]
        if isinstance(why, UserError):
            if raise_errors:
                raise why
            out.status, out.reason = "failed", f"{name}: {why}"
            out.diagnostic = _diagnostic(ref, name)
            return out
        if why is not None:
            out.notes.append(f"{name} {'computed' if why == 'no earlier result' else 'recomputed: ' + why}")
    return out


def _import_plotting() -> None:
    """Import the plot modules (and matplotlib with them); an import that fails is left for the plot to report."""
    try:
        for module in ("rig.groundtruth.plot", "rig.sync.plot"):
            importlib.import_module(module)
    except ImportError as exc:
        log.debug("plot modules not imported ahead: %s", exc)


def prepare_session(refs: list[TakeRef], track_config: TrackConfig, size_px: int, progress: bool,
                    high_precision: bool = False) -> list[TakeOutcome]:
    return [prepare_take(r, track_config=track_config, size_px=size_px, progress=progress,
                         high_precision=high_precision) for r in refs]


def track_session(session: Path, *, takes: list[str] | None = None, config: TrackConfig | None = None,
                  progress: bool = False, plot: bool = True, allow_truncated: bool = False, work: Path | None = None
                  ) -> list[TakeOutcome]:
    """``rig track SESSION``: the ceiling pass of every take (or those named), reused where current.

    The first failing take raises: a person tracking one session wants its error, not a table.
    """
    refs = session_takes(Path(session), takes=takes, work=work)
    cfg = config or TrackConfig()
    return [prepare_take(r, track_config=cfg, size_px=PackageConfig().size_px, progress=progress, plot=plot,
                         stages=("ceiling",), raise_errors=True, allow_truncated=allow_truncated) for r in refs]


def sync_session(session: Path, *, takes: list[str] | None = None, progress: bool = False, plot: bool = True,
                 max_drift_ppm: float = 1000.0, work: Path | None = None) -> list[TakeOutcome]:
    """``rig sync SESSION``: the pulse signals of both videos and the sync of every take (or those named)."""
    refs = session_takes(Path(session), takes=takes, work=work)
    return [prepare_take(r, track_config=TrackConfig(), size_px=PackageConfig().size_px, progress=progress,
                         plot=plot, max_drift_ppm=max_drift_ppm, stages=("ceiling_signal", "wall", "sync"),
                         raise_errors=True) for r in refs]
