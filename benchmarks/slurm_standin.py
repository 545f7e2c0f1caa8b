"""The README's Slurm example through dask-jobqueue, on one machine: a stand-in for Slurm's commands.

    pip install dask-jobqueue
    python benchmarks/slurm_standin.py [--out /tmp/slurm_standin] [--sessions 3]

``sbatch`` here runs the job script dask-jobqueue writes (its ``#SBATCH`` lines are only printed), ``scancel``
stops it, ``squeue`` lists nothing: so the worker command line, the thread and process counts and the client's
handling of workers that start later are those of a real Slurm cluster, the queueing is not. Simulates tiny
sessions, runs the README's script (job_cpu=2, two single-thread workers per job, one job), then checks the
dataset with `rig verify` and against a serial `rig process` of the same sessions.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import stat
import sys
import time
from pathlib import Path

from rig.package.dataset import verify
from rig.package.take import PackageConfig
from rig.pipeline import process
from rig.sim.config import build_config
from rig.sim.session import simulate_session

SBATCH = """#!/bin/bash
script="${@: -1}"
copy=$(mktemp "$STANDIN/job-XXXX.sh"); cp "$script" "$copy"   # dask-jobqueue deletes its file on return
grep '^#SBATCH' "$copy" >&2
setsid bash "$copy" > "$copy.log" 2>&1 < /dev/null &
echo "Submitted batch job $!"
"""
SCANCEL = """#!/bin/bash
for id in "$@"; do kill -TERM -- "-$id" 2>/dev/null || kill -TERM "$id" 2>/dev/null; done; exit 0
"""


def _commands(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in (("sbatch", SBATCH), ("scancel", SCANCEL), ("squeue", "#!/bin/bash\nexit 0\n")):
        (folder / name).write_text(text)
        (folder / name).chmod(stat.S_IRWXU)


def _files(dataset: Path) -> dict[str, bytes]:
    return {str(p.relative_to(dataset)): p.read_bytes() for p in sorted((dataset / "real-shot").rglob("*"))
            if p.is_file()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/slurm_standin")
    ap.add_argument("--sessions", type=int, default=3)
    args = ap.parse_args()
    import dask
    from dask_jobqueue import SLURMCluster

    out = Path(args.out)
    _commands(out / "bin")
    os.environ["PATH"] = f"{out / 'bin'}{os.pathsep}{os.environ['PATH']}"
    os.environ["STANDIN"] = str(out / "bin")
    sessions = []
    for k in range(args.sessions):
        session = out / "sessions" / f"s{k}"
        if not (session / "session.yaml").is_file():
            simulate_session(session, build_config("tiny", overrides={"seed": k, "name": f"s{k}"}), overwrite=True)
        shutil.rmtree(session / "processed", ignore_errors=True)
        sessions.append(session)
    config = PackageConfig(clip_frames=25)
    dataset, serial = out / "ds", out / "ds-serial"
    for d in (dataset, serial):
        shutil.rmtree(d, ignore_errors=True)

    # The README's script, with a small job.
    dask.config.set({"distributed.scheduler.allowed-failures": 2})
    cluster = SLURMCluster(cores=2, processes=2, job_cpu=2, memory="4GB", walltime="01:00:00", queue="cpu",
                           job_extra_directives=["--constraint=avx2"])
    print(cluster.job_script(), flush=True)
    start = time.perf_counter()
    cluster.scale(jobs=1)
    summary = process(sessions, dataset, scheduler=cluster.scheduler_address, progress=True, config=config,
                      report=False)
    took_s = time.perf_counter() - start
    cluster.close()
    print(summary.format())
    problems = verify(dataset)
    process(sessions, serial, config=config, report=False)  # the stages are cached: packaging is compared
    same_manifest = (json.loads((dataset / "manifest.json").read_text())["clips"]
                     == json.loads((serial / "manifest.json").read_text())["clips"])
    same = same_manifest and _files(dataset) == _files(serial)
    print(f"{len(summary.outcomes)} takes in {took_s:.1f} s (the workers' start included); rig verify: "
          f"{problems or 'passes'}; the same clips and manifest entries as a serial run: {same}")
    return 0 if not summary.failed and not problems and same else 1


if __name__ == "__main__":
    sys.exit(main())
