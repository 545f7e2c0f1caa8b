"""``rig process --scheduler ADDRESS`` / ``--local-workers N``: every take as one task on a Dask cluster.

A task is the take's own loop, :func:`~rig.pipeline.takes.prepare_take` (the function ``--jobs`` runs, take by
take), then its packaging into ``DATASET/.staging/<round>/<session>-<take>/``
(:func:`~rig.pipeline.staging.stage_package`)
on the shared file system. The client stays the dataset's one writer: it holds the dataset lock, and moves the
staged clips in and writes the manifest in the command line's order of sessions and takes
(:func:`~rig.pipeline.staging.commit_package`), so the dataset is the one a serial run makes.

A worker that dies while running a task (killed, out of memory, its node gone) has the task run again on another
worker; after :data:`RETRIES` such reruns the take is reported failed (the scheduler's ``allowed-failures``: set for
the cluster ``--local-workers`` starts; a scheduler of your own uses its own setting). ``dask.distributed`` is
the optional ``cluster`` extra: nothing here imports it before it is asked for.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import sys
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nlos_core.errors import MediaError, UserError, error_text
from rig.groundtruth.track import TrackConfig
from rig.package.take import PackageConfig
from rig.pipeline.takes import TakeOutcome, TakeRef, prepare_take

if TYPE_CHECKING:
    from distributed import Client

    from rig.pipeline.staging import StagedTake

log = logging.getLogger(__name__)

RETRIES = 2
"""How many times a take is run again after the worker running it died (or its task raised an unexpected error)."""

EXTRA = "pip install 'nlos-rig[cluster]' (in a checkout: pip install -e '.[cluster]')"
CONNECT_S = 20.0
"""How long the client waits for a scheduler to answer."""

TakeKey = tuple[str, str]  # (session label, take name)


def require_distributed(option: str) -> None:
    """Refuse ``option`` (``--scheduler``/``--local-workers``) with one line when dask.distributed is missing."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise UserError(f"{option} needs the optional cluster extra (dask.distributed), which is not installed: "
                        f"{EXTRA}") from None


@contextlib.contextmanager
def connect(scheduler: str | None, local_workers: int) -> Iterator[Client]:
    """A client of the scheduler at ``scheduler``, or of a LocalCluster of ``local_workers`` processes."""
    require_distributed("--scheduler" if scheduler else "--local-workers")
    import dask
    from distributed import Client, LocalCluster

    # Dask logs every worker's start and stop at INFO: shown with -vv only, its warnings (a worker lost) always.
    root = logging.getLogger().getEffectiveLevel()
    logging.getLogger("distributed").setLevel(root if root <= logging.DEBUG else max(root, logging.WARNING))
    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_S)
        except (OSError, TimeoutError, ValueError) as exc:  # nothing there, or not an address
            raise UserError(f"--scheduler {scheduler}: no Dask scheduler answers there within {CONNECT_S:.0f} s "
                            f"({exc}); start one with `dask scheduler` and workers with `dask worker {scheduler}`"
                            ) from None
        with client:
            yield client
        return
    # One thread per worker process: a take already runs its two video passes side by side, and OpenCV and
    # numpy use the cores they are given; a worker that dies takes one take with it, not several.
    with dask.config.set({"distributed.scheduler.allowed-failures": RETRIES}), \
            LocalCluster(n_workers=local_workers, threads_per_worker=1, processes=True, dashboard_address=None) \
            as cluster, Client(cluster) as client:
        yield client


@dataclass
class TakeDone:
    """What a take's task hands back: its outcome, its package digest (None when it failed before) and its
    staged packaging (a StagedTake, the error packaging it raised, or None when the dataset holds that digest)."""

    outcome: TakeOutcome
    digest: str | None = None
    staged: StagedTake | UserError | OSError | None = None


def take_task(ref: TakeRef, track_config: TrackConfig, config: PackageConfig, staging: Path, report: bool,
              held_digest: str | None) -> TakeDone:
    """One take on a worker: its stages brought up to date, then packaged into ``staging`` unless the dataset
    already holds clips of the same digest (``held_digest``: then the client decides whether to keep them)."""
    from rig.pipeline.staging import package_digest

    outcome = prepare_take(ref, track_config=track_config, size_px=config.size_px,
                           high_precision=config.high_precision)
    if outcome.status != "ok":
        return TakeDone(outcome)
    try:
        digest = package_digest(ref, config)
    except UserError as exc:
        outcome.status, outcome.reason = "failed", f"package: {exc}"
        return TakeDone(outcome)
    if digest == held_digest:
        return TakeDone(outcome, digest)
    return TakeDone(outcome, digest, _stage(ref, staging, config, report))


def _stage(ref: TakeRef, staging: Path, config: PackageConfig, report: bool) -> StagedTake | UserError | OSError:
    """:func:`stage_package`, its user or environment error returned (the client reports it at the take's turn)."""
    from rig.pipeline.staging import stage_package

    try:
        return stage_package(ref, staging, config, report)
    except (UserError, OSError) as exc:
        return exc


def _absolute(ref: TakeRef) -> TakeRef:
    """``ref`` with its session folder and result folder absolute: a worker's working folder is not the client's.
    The session as typed (``layout.session``) is kept: outcomes name it as a serial run does."""
    sess = copy.copy(ref.session)
    object.__setattr__(sess, "folder", ref.session.folder.absolute())
    return TakeRef(sess, ref.take, dataclasses.replace(ref.layout, root=ref.layout.root.absolute()))


def _run_staging(staging: Path, token: str) -> Path:
    """This round's own staging folder, absolute (a worker's working folder is not the client's): a task that
    outlives its run (running when the client stopped) finds it gone and writes nothing."""
    folder = staging.absolute() / token
    folder.mkdir(parents=True)
    return folder


def _key(ref: TakeRef) -> TakeKey:
    return ref.session.label, ref.take.name


def _died(ref: TakeRef, exc: BaseException) -> str:
    tries = getattr(exc, "allowed_failures", RETRIES) + 1
    return (f"worker process died while running it, {tries} time(s) (killed, e.g. by the out-of-memory killer, a "
            "signal or its node going away); rerun to resume")


def run_takes(client: Client, todo: Sequence[Sequence[TakeRef]], held: dict[TakeKey, str | None], staging: Path,
              config: PackageConfig, track_config: TrackConfig, report: bool, progress: bool
              ) -> tuple[list[tuple[TakeOutcome, TakeRef]], dict[TakeKey, str], dict[TakeKey, Any]]:
    """Every take of ``todo`` as a task -> (outcome, ref) in command-line order, the package digests the workers
    found, and the takes they staged (a StagedTake or the error packaging raised).

    One bar over all takes and a status line per take as it ends (stderr, unless not ``progress``).
    """
    from distributed import as_completed
    from distributed.scheduler import KilledWorker
    from tqdm import tqdm

    refs = [r for session in todo for r in session]
    token = uuid.uuid4().hex[:8]
    staging = _run_staging(staging, token)
    futures = {}
    for r in refs:
        future = client.submit(take_task, _absolute(r), track_config, config, staging, report,
                               held.get(_key(r)), key=f"rig-take-{r.session.label}/{r.take.name}-{token}",
                               retries=RETRIES, pure=False)
        futures[future] = r
    done: dict[TakeKey, TakeDone] = {}
    with tqdm(total=len(refs), unit="take", desc="takes", disable=not progress, file=sys.stderr) as bar:
        for future in as_completed(futures):
            r = futures[future]
            try:
                result: TakeDone = future.result()
            except KilledWorker as exc:
                result = TakeDone(TakeOutcome(str(r.layout.session), r.take.name, "failed", _died(r, exc),
                                              paths=r.paths))
            except (UserError, OSError) as exc:  # raised outside the take's own error handling (pickled back)
                result = TakeDone(TakeOutcome(str(r.layout.session), r.take.name, "failed", error_text(exc),
                                              paths=r.paths))
            result.outcome.paths = r.paths
            done[_key(r)] = result
            if progress:
                o = result.outcome
                bar.write(f"{r.label}: {o.status}" + (f" ({o.reason})" if o.reason else
                                                      f" ({'; '.join(o.notes)})" if o.notes else ""), file=sys.stderr)
            bar.update()
    prepared = [(done[_key(r)].outcome, r) for r in refs]
    digests = {k: d.digest for k, d in done.items() if d.digest is not None}
    staged = {k: d.staged for k, d in done.items() if d.staged is not None}
    return prepared, digests, staged


def stage_takes(client: Client, refs: Sequence[TakeRef], staging: Path, config: PackageConfig, report: bool
                ) -> dict[TakeKey, Any]:
    """Package ``refs`` into ``staging`` on the workers (the takes a worker found in the dataset that a rerun
    packages again after all: they follow a changed take, or their clip files are not intact)."""
    from distributed.scheduler import KilledWorker

    if not refs:
        return {}
    token = uuid.uuid4().hex[:8]
    staging = _run_staging(staging, token)
    futures = [client.submit(_stage, _absolute(r), staging, config, report, retries=RETRIES, pure=False,
                             key=f"rig-package-{r.session.label}/{r.take.name}-{token}") for r in refs]
    out: dict[TakeKey, Any] = {}
    for r, future in zip(refs, futures, strict=True):
        try:
            out[_key(r)] = future.result()
        except KilledWorker as exc:
            out[_key(r)] = MediaError(f"{r.label}: {_died(r, exc)}")
    return out
