"""The heavy, independent part of ``rig process``: every take's stages, session by session, in worker processes
if asked (``--jobs N``), with a failing or dying worker reported per session."""

from __future__ import annotations

import logging
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from nlos_core.errors import UserError, error_text
from nlos_core.waiting import result_of
from rig.groundtruth.track import TrackConfig
from rig.pipeline.takes import TakeOutcome, TakeRef, prepare_session

log = logging.getLogger(__name__)


def prepare_all(todo: list[list[TakeRef]], track_config: TrackConfig, size_px: int, progress: bool, jobs: int,
                high_precision: bool = False) -> list[tuple[TakeOutcome, TakeRef]]:
    """Tracking, the wall pass and sync of every take: the heavy, independent part (worker processes if asked)."""
    if jobs > 1 and len(todo) > 1:
        results = _prepare_in_workers(todo, track_config, size_px, jobs, high_precision)
    else:
        results = [prepare_session(refs, track_config, size_px, progress, high_precision) for refs in todo]
    return [(o, r) for refs, outs in zip(todo, results, strict=True) for o, r in zip(outs, refs, strict=True)]


def _worker_started() -> None:
    """A worker ends quietly on SIGTERM: the pool terminates its idle workers with it when one of them died, and
    a forked worker would otherwise run the parent's handler (SIGTERM as Ctrl-C) and print a traceback."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


WORKER_DIED = "worker process died (killed, e.g. by the out-of-memory killer or a signal)"


def _failed_session(refs: list[TakeRef], reason: str) -> list[TakeOutcome]:
    return [TakeOutcome(str(r.layout.session), r.take.name, "failed", reason, paths=r.paths) for r in refs]


def _prepare_in_workers(todo: list[list[TakeRef]], track_config: TrackConfig, size_px: int, jobs: int,
                        high_precision: bool = False) -> list[list[TakeOutcome]]:
    """:func:`prepare_session` of each session in worker processes -> each session's outcomes, in order.

    An error a worker raises fails only its session's takes. A worker that dies breaks the whole pool, and every
    session not finished by then with it: those are run again, each in a worker of its own, so that only the
    sessions whose own worker dies are reported failed (a bug still raises, with the worker's traceback).
    """
    results: dict[int, list[TakeOutcome]] = {}
    broken: list[int] = []

    def run(pool: ProcessPoolExecutor, indices: list[int]) -> None:
        futures = {i: pool.submit(prepare_session, todo[i], track_config, size_px, False, high_precision)
                   for i in indices}
        for i, future in futures.items():
            try:
                results[i] = result_of(future)
            except BrokenProcessPool:
                broken.append(i)
            except (UserError, OSError) as exc:
                results[i] = _failed_session(todo[i], error_text(exc))

    with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), initializer=_worker_started) as pool:
        run(pool, list(range(len(todo))))
    if broken:
        again, broken[:] = list(broken), []
        log.warning("a worker process died: running the %d session(s) it left unfinished again, one per worker",
                    len(again))
        for i in again:
            with ProcessPoolExecutor(max_workers=1, initializer=_worker_started) as pool:
                run(pool, [i])
        for i in broken:
            results[i] = _failed_session(todo[i], WORKER_DIED)
    return [results[i] for i in range(len(todo))]
