"""The paper's Table 2 at reduced scale, over seeds: PAC-Net, its ablations and the CNN baseline on simulator
clips, with the authors' model conventions (the defaults) and without them (``LEGACY_OPTIONS``).

    python benchmarks/ablation_table.py [--work DIR] [--seeds 1,2,3] [--epochs 30]
                                        [--models cnn,cnet,cnet-w,pnet,pacnet,pacnet-w]
                                        [--legacy-models cnn,cnet,pnet,pacnet] [--test-takes 2]

For every seed S: simulates a session (``rig simulate --preset tiny --seed S``: 3 x 2.5 m room, 128 x 96 wall
camera at 25 fps; ``--takes`` takes of ``--walk-s`` s), packages it with ``rig process`` into clips of
``--clip-frames`` frames, puts the clips of the last ``--test-takes`` takes in the test split and the rest in
train (by take, never by clip), and trains every row twice on that one dataset (the session is shared by the two
convention variants of a seed):

- ``official``: ``build_model``'s defaults, which follow the authors' code where the paper is silent (decoder
  Sigmoid/Tanh, N(0, 0.01) linear layers, warm-up routing through the warm-up P-Cell; see model/conventions.py);
- ``legacy``: :data:`model.conventions.LEGACY_OPTIONS` (bare linear decoders, torch's initialisation, the last
  warm-up difference through the tracking P-Cell), only the rows of ``--legacy-models``.

Each run uses the project's trainer (``model.train.train``: AdamW + cosine annealing, loss x + 500 v) with
``run.seed = S`` (initial weights, shuffling, windows), so a seed changes both the data and the
initialisation. The best checkpoint of each run is evaluated on the test clips with ``model.evaluate.evaluate``
(whole clips, tracking stage only, per-clip metrics in metres averaged over clips). All data are simulated and
packaged first, so a seed whose session does not package stops the script before any training.

Output: per convention variant, each row's mean and standard deviation over seeds (sample std, ddof 1), and a
statement, computed here, of whether PAC-Net's lead over C-Net, P-Net and the CNN (and PAC-Net + Warm-up's over
C-Net + Warm-up) holds: per pair and metric the mean difference (other - PAC-Net; > 0 means PAC-Net is better,
every metric is lower-is-better), that difference over the pooled std sqrt((s_a^2 + s_b^2) / 2), the paired
difference per seed (mean / std of the per-seed differences) and in how many seeds PAC-Net was better. Written to
WORK/table.md, WORK/table.txt and WORK/results.json (updated after every run, so an interrupted run keeps what it
finished; ``--reuse`` then evaluates finished runs again without retraining and trains only the rest).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# name -> (model name, options; "W" stands for --warmup), in Table 2's row order.
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "cnn": ("cnn", {}),
    "cnet": ("cnet", {"warmup": 0}),
    "cnet-w": ("cnet", {"warmup": "W"}),
    "pnet": ("pnet", {}),
    "pacnet": ("pacnet", {"warmup": 0}),
    "pacnet-w": ("pacnet", {"warmup": "W"}),
}
CONVENTIONS = ("official", "legacy")
# (metric key, column header, display factor): Table 2's columns, as model.metrics.format_table shows them.
COLUMNS: tuple[tuple[str, str, float], ...] = (
    ("rms_x", "RMS_x (x1e-2 m)", 1e-2),
    ("rms_v", "RMS_v (x1e-3 m/frame)", 1e-3),
    ("area", "Area (m^2/frame)", 1.0),
    ("dtw", "DTW (m/frame)", 1.0),
    ("pcm", "PCM (1/frame)", 1.0),
)
METRICS = tuple(k for k, _, _ in COLUMNS)
# (PAC-Net row, row it should beat): the lead the issue asks about, plus the warm-up pair where both ran.
PAIRS: tuple[tuple[str, str], ...] = (("pacnet", "cnet"), ("pacnet", "pnet"), ("pacnet", "cnn"),
                                      ("pacnet-w", "cnet-w"))
REFERENCE = "Mean train position"
CLEAR_SD = 2.0
"""A lead of at least this many pooled standard deviations, in every seed, is called clear."""


def parse_list(text: str, allowed: Sequence[str], option: str) -> list[str]:
    """'a,b' -> ['a', 'b']; SystemExit naming the option and the allowed names for an unknown one."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in allowed]
    if bad:
        raise SystemExit(f"{option}: unknown {', '.join(bad)} (expected some of {', '.join(allowed)})")
    return names


def parse_seeds(text: str) -> list[int]:
    """'1,2,3' -> [1, 2, 3]; SystemExit on anything but distinct integers."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise SystemExit(f"--seeds: expected distinct integers, got {text!r}")
    return seeds


def make_dataset(work: Path, seed: int, args: argparse.Namespace) -> tuple[Path, Path, dict[str, Any]]:
    """Simulate and package seed ``seed`` (unless already there with --reuse) -> (dataset, split file, summary)."""
    from rig.cli import main as rig

    session, dataset = work / "session", work / "dataset"
    if not (args.reuse and (session / "session.yaml").is_file()):
        code = rig(["simulate", "-q", "--overwrite", "--preset", "tiny", "--takes", str(args.takes), "--walk-s",
                    str(args.walk_s), "--seed", str(seed), str(session)])
        if code:
            raise SystemExit(f"seed {seed}: rig simulate failed with exit code {code}")
    if not (args.reuse and (dataset / "manifest.json").is_file()):
        code = rig(["process", "-q", "--no-report", "--force", str(session), "--out", str(dataset),
                    "--clip-frames", str(args.clip_frames), "--stride", str(args.clip_frames), "--min-markers", "3"])
        if code:
            raise SystemExit(f"seed {seed}: rig process {session} failed with exit code {code} (see the line "
                             "above); choose other --seeds")
    manifest = json.loads((dataset / "manifest.json").read_text(encoding="utf-8"))
    takes = sorted({c["take"] for c in manifest["clips"]})
    if len(takes) < args.test_takes + 1:
        raise SystemExit(f"seed {seed}: {dataset}: clips from {len(takes)} take(s); need at least "
                         f"{args.test_takes + 1} (--test-takes {args.test_takes} for the test split, one to train)")
    test_takes = takes[-args.test_takes:]
    split = {"train": [c["id"] for c in manifest["clips"] if c["take"] not in test_takes], "val": [],
             "test": [c["id"] for c in manifest["clips"] if c["take"] in test_takes]}
    split_file = work / "split.json"
    split_file.write_text(json.dumps(split, indent=1), encoding="utf-8")
    summary = {"clips": len(manifest["clips"]), "takes": len(takes), "train_clips": len(split["train"]),
               "test_clips": len(split["test"]), "test_takes": test_takes}
    print(f"seed {seed}: {len(manifest['clips'])} clips of {args.clip_frames} frames from {len(takes)} takes; "
          f"train {len(split['train'])}, test {len(split['test'])} (takes {', '.join(test_takes)})")
    return dataset, split_file, summary


def mean_position_reference(dataset: Path, split_file: Path) -> dict[str, float]:
    """The metrics of predicting, at every test frame, the mean true position of the training clips.

    Not a row of the paper: a floor that says whether the briefly trained models learnt more than where the
    walker usually is.
    """
    import numpy as np

    from model.data import load_route
    from model.metrics import aggregate, clip_metrics

    ids = json.loads(split_file.read_text(encoding="utf-8"))
    mean_xy = np.concatenate([load_route(dataset / "real-shot" / c)[0] for c in ids["train"]]).mean(axis=0)
    per_clip = []
    for c in ids["test"]:
        route, map_size = load_route(dataset / "real-shot" / c)
        per_clip.append(clip_metrics(np.broadcast_to(mean_xy, route.shape), route, map_size))
    return aggregate(per_clip)


def loss_log(run: Path) -> list[dict[str, float]]:
    """RUN/metrics.csv -> [{epoch, step, train_loss, train_loss_x, seconds}, ...] (numbers only)."""
    keep = ("epoch", "step", "train_loss", "train_loss_x", "seconds")
    with (run / "metrics.csv").open(newline="", encoding="utf-8") as f:
        return [{k: float(r[k]) for k in keep if r.get(k)} for r in csv.DictReader(f)]


def model_options(name: str, convention: str, args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """Row name, convention variant -> (model name, build_model options with every convention key explicit).

    Explicit because a checkpoint whose options lack a convention key is read back as a legacy one
    (``model.registry.saved_options``): the official runs must say so.
    """
    from model.conventions import LEGACY_OPTIONS, is_convention
    from model.registry import model_option_defaults

    model_name, raw = VARIANTS[name]
    options: dict[str, Any] = {k: (args.warmup if v == "W" else v) for k, v in raw.items()}
    options["hidden"] = args.hidden
    options["backbone_width"] = args.backbone_width
    for key, default in model_option_defaults(model_name).items():
        if is_convention(key):
            options[key] = LEGACY_OPTIONS[key] if convention == "legacy" else default
    return model_name, options


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Values over seeds -> (mean, sample standard deviation; NaN for fewer than 2 finite values)."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return math.nan, math.nan
    return statistics.fmean(finite), (statistics.stdev(finite) if len(finite) > 1 else math.nan)


def summarise(per_seed: Mapping[int, Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """{seed: {metric: value}} -> {metric: {mean, std, n}} over the seeds."""
    out = {}
    for key in METRICS:
        values = [float(m[key]) for m in per_seed.values()]
        mean, std = mean_std(values)
        out[key] = {"mean": mean, "std": std, "n": len(values)}
    return out


def lead(a: Mapping[int, Mapping[str, float]], b: Mapping[int, Mapping[str, float]], metric: str
         ) -> dict[str, float]:
    """Per-seed metrics of PAC-Net (a) and of the row it should beat (b) -> the lead of a over b on ``metric``.

    ``diff`` = mean(b) - mean(a) (> 0: a is better, all metrics are lower-is-better), ``pooled_sd`` =
    sqrt((s_a^2 + s_b^2) / 2), ``sd`` = diff / pooled_sd; ``paired_mean`` / ``paired_sd`` of the per-seed
    differences b - a over the seeds both ran, and ``wins`` of ``seeds`` where a was better.
    """
    seeds = sorted(set(a) & set(b))
    ma, sa = mean_std([a[s][metric] for s in seeds])
    mb, sb = mean_std([b[s][metric] for s in seeds])
    pooled = math.sqrt((sa * sa + sb * sb) / 2) if math.isfinite(sa) and math.isfinite(sb) else math.nan
    diffs = [b[s][metric] - a[s][metric] for s in seeds]
    pm, psd = mean_std(diffs)
    diff = mb - ma
    return {"diff": diff, "pooled_sd": pooled, "sd": diff / pooled if pooled > 0 else math.nan,
            "paired_mean": pm, "paired_sd": psd, "wins": sum(d > 0 for d in diffs), "seeds": len(seeds)}


def verdict(stat: Mapping[str, float]) -> str:
    """A lead's numbers -> 'clear' (>= CLEAR_SD pooled SDs and better in every seed), 'holds' (better on
    average), 'reversed' (worse on average) or 'n/a'."""
    if not math.isfinite(stat["diff"]):
        return "n/a"
    if stat["diff"] <= 0:
        return "reversed"
    if math.isfinite(stat["sd"]) and stat["sd"] >= CLEAR_SD and stat["wins"] == stat["seeds"]:
        return "clear"
    return "holds"


def fmt(value: float, factor: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value / factor:.4g}"


def convention_table(rows: Mapping[str, Mapping[int, Mapping[str, float]]], labels: Mapping[str, str],
                     details: Mapping[str, Mapping[str, Any]]) -> str:
    """{row: {seed: metrics}} -> a Markdown table of mean ± std over seeds per metric (Table 2's columns)."""
    head = ["Model", "seeds", "params", "train s (mean)", *(h for _, h, _ in COLUMNS)]
    out = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for name, per_seed in rows.items():
        s = summarise(per_seed)
        d = details.get(name, {})
        params = f"{d['parameters'] / 1e6:.2f} M" if d else "0"
        train_s = f"{d['train_s']:.0f}" if d else "0"
        cells = [f"{fmt(s[k]['mean'], f)} ± {fmt(s[k]['std'], f)}" for k, _, f in COLUMNS]
        out.append("| " + " | ".join([labels.get(name, name), str(len(per_seed)), params, train_s, *cells]) + " |")
    return "\n".join(out)


def lead_lines(rows: Mapping[str, Mapping[int, Mapping[str, float]]], labels: Mapping[str, str]
               ) -> tuple[list[str], list[dict[str, Any]]]:
    """{row: {seed: metrics}} of one convention variant -> (Markdown lines, records) of every PAIRS lead."""
    lines, records = [], []
    for a, b in PAIRS:
        if a not in rows or b not in rows:
            continue
        stats = {m: lead(rows[a], rows[b], m) for m in METRICS}
        verdicts = {m: verdict(st) for m, st in stats.items()}
        held = [m for m in METRICS if verdicts[m] in ("holds", "clear")]
        cells = "; ".join(
            f"{m} {verdicts[m]}: {fmt(st['diff'], f)} ({st['sd']:+.2f} pooled SD; paired {fmt(st['paired_mean'], f)}"
            f" ± {fmt(st['paired_sd'], f)}, better in {st['wins']}/{st['seeds']} seeds)"
            for (m, _, f), st in zip(COLUMNS, stats.values(), strict=True))
        x = stats["rms_x"]
        lines.append(f"- {labels[a]} vs {labels[b]}: lead on RMS_x **{verdicts['rms_x']}** "
                     f"({x['sd']:+.2f} pooled SD, better in {x['wins']}/{x['seeds']} seeds); holds on "
                     f"{len(held)}/{len(METRICS)} metrics. Per metric (difference in the column's unit): {cells}.")
        records.append({"pacnet_row": a, "other_row": b, "stats": stats, "verdicts": verdicts,
                        "holds_on": held})
    return lines, records


def report(args: argparse.Namespace, seeds: Sequence[int], results: Mapping[str, Any]) -> tuple[str, dict]:
    """Collected runs -> (Markdown text, the summary part of results.json)."""
    runs: dict[str, dict[str, dict[int, dict[str, float]]]] = {c: {} for c in CONVENTIONS}
    labels: dict[str, str] = {REFERENCE: REFERENCE}
    details: dict[str, dict[str, dict[str, Any]]] = {c: {} for c in CONVENTIONS}
    for r in results["runs"]:
        runs[r["convention"]].setdefault(r["variant"], {})[r["seed"]] = r["metrics"]
        labels[r["variant"]] = r["label"]
        d = details[r["convention"]].setdefault(r["variant"], {"parameters": r["parameters"], "train_s": 0.0})
        d["train_s"] += r["train_s"] / len(seeds)
    reference = {int(s): v for s, v in results["reference"].items()}
    lines = [f"# Table 2 at reduced scale over seeds {', '.join(map(str, seeds))}", "",
             notes(args, seeds), ""]
    if len(seeds) < 3:
        lines += [f"**{len(seeds)} seed(s) only: the standard deviations (nan for one seed) and the leads in "
                  "pooled SD do not rank anything; use at least 3 seeds.**", ""]
    summary: dict[str, Any] = {}
    for conv in CONVENTIONS:
        if not runs[conv]:
            continue
        order = [n for n in VARIANTS if n in runs[conv]]
        rows = {n: runs[conv][n] for n in order}
        title = ("official conventions (build_model defaults)" if conv == "official"
                 else "without them (LEGACY_OPTIONS)")
        ll, records = lead_lines(rows, labels)
        lines += [f"## {title}", "", convention_table({**rows, REFERENCE: reference}, labels, details[conv]), "",
                  f"PAC-Net's lead ({conv}): difference = other row - PAC-Net (> 0: PAC-Net better); "
                  f"'clear' = at least {CLEAR_SD:g} pooled SD and better in every seed.", "", *ll, ""]
        summary[conv] = {"rows": {n: summarise(r) for n, r in rows.items()}, "lead": records}
    summary["reference"] = summarise(reference) if reference else {}
    return "\n".join(lines), summary


def notes(args: argparse.Namespace, seeds: Sequence[int]) -> str:
    return (f"Simulator data (preset tiny, {args.takes} takes of {args.walk_s:g} s per seed, the last "
            f"{args.test_takes} takes as test), clips of {args.clip_frames} frames at {args.image_size} x "
            f"{args.image_size} px; encoders of backbone width {args.backbone_width}, hidden {args.hidden}; "
            f"trained {args.epochs} epochs of {args.windows_per_clip} windows per clip (batch {args.batch_size}, lr "
            f"{args.lr:g}, window {args.window}); '+ Warm-up' rows: W = {args.warmup}, scored on frames W..T, the "
            f"others on all frames. Seed S sets both `rig simulate --seed S` and the training seed; "
            f"{len(seeds)} seeds; mean ± sample std over seeds of each seed's mean over its test clips. "
            f"'{REFERENCE}': a constant prediction, for reference (not in the paper). Metrics in metres "
            "(per frame where so marked), lower is better.")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=REPO / "out" / "ablation_table", help="working folder")
    p.add_argument("--seeds", default="1,2,3", help="comma-separated seeds (simulation and training)")
    p.add_argument("--models", default=",".join(VARIANTS), help=f"rows with the official conventions "
                   f"({', '.join(VARIANTS)})")
    p.add_argument("--legacy-models", default="cnn,cnet,pnet,pacnet",
                   help="rows also trained with LEGACY_OPTIONS ('' for none)")
    p.add_argument("--takes", type=int, default=8)
    p.add_argument("--test-takes", type=int, default=2, help="last takes of each seed's session in the test split")
    p.add_argument("--walk-s", type=float, default=8.0)
    p.add_argument("--clip-frames", type=int, default=64)
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--window", type=int, default=32, help="training window T' (frames, warm-up included)")
    p.add_argument("--warmup", type=int, default=8, help="W of the '+ Warm-up' rows")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--backbone-width", type=int, default=8,
                   help="channels of every ResNet's stem and first stage (64: torchvision's, the paper's)")
    p.add_argument("--windows-per-clip", type=int, default=8, help="random training windows per clip and epoch")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--device", default="cpu", help="training device (cpu, cuda, auto)")
    p.add_argument("--reuse", action="store_true", help="keep WORK's sessions, datasets and finished runs")
    p.add_argument("--data-only", action="store_true",
                   help="simulate and package every seed, then stop (checks that the seeds package)")
    args = p.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    official = parse_list(args.models, list(VARIANTS), "--models")
    legacy = parse_list(args.legacy_models, list(VARIANTS), "--legacy-models")
    if args.test_takes < 1:
        raise SystemExit(f"--test-takes: expected an integer >= 1, got {args.test_takes}")

    import torch

    from model import build_model
    from model.config import config_from_dict
    from model.evaluate import evaluate, write_outputs
    from model.train import train

    torch.set_num_threads(args.threads)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data: dict[int, tuple[Path, Path]] = {}
    results: dict[str, Any] = {"args": {k: str(v) for k, v in vars(args).items()}, "seeds": {}, "reference": {},
                               "runs": []}
    for seed in seeds:  # all data first: a seed that does not package stops the script before hours of training
        t, cpu = time.perf_counter(), time.process_time()
        dataset, split_file, summary = make_dataset(work / f"seed{seed}", seed, args)
        data[seed] = dataset, split_file
        results["seeds"][seed] = {**summary, "data_s": round(time.perf_counter() - t, 1),
                                 "data_cpu_s": round(time.process_time() - cpu, 1)}
        results["reference"][seed] = mean_position_reference(dataset, split_file)
    print(f"data of {len(seeds)} seeds ready in {time.perf_counter() - t0:.0f} s")
    if args.data_only:
        return 0

    eval_device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    jobs = [(seed, conv, name) for seed in seeds for conv in CONVENTIONS
            for name in (official if conv == "official" else legacy)]
    for i, (seed, conv, name) in enumerate(jobs, 1):
        dataset, split_file = data[seed]
        model_name, options = model_options(name, conv, args)
        config = config_from_dict({
            "data": {"window": args.window, "image_size": args.image_size, "workers": 0,
                     "split_file": str(split_file), "windows_per_clip": args.windows_per_clip},
            "model": {"name": model_name, "options": options},
            "optim": {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr},
            "run": {"seed": seed, "device": args.device, "val_batch_size": 4, "keep_checkpoints": 1},
        }, "benchmarks/ablation_table.py")
        run = work / f"seed{seed}" / "runs" / conv / name
        params = sum(q.numel() for q in build_model(model_name, **options).parameters())
        t, cpu = time.perf_counter(), time.process_time()
        if not (args.reuse and (run / "best.pt").is_file()):
            if run.exists():
                shutil.rmtree(run)
            train(config, dataset, run, progress=False)
        train_s, train_cpu_s = time.perf_counter() - t, time.process_time() - cpu
        ev = evaluate(run, dataset, split="test", batch_size=4, split_file=split_file, device=eval_device)
        write_outputs(ev, run / "eval")
        metrics = {k: float(ev.mean[k]) for k in METRICS}
        results["runs"].append({"seed": seed, "convention": conv, "variant": name, "label": ev.label,
                                "model": model_name, "options": options, "parameters": params,
                                "train_s": round(train_s, 1),
                                "train_cpu_s": round(train_cpu_s, 1), "test_clips": len(ev.clips), "metrics": metrics,
                                "train_loss": loss_log(run)})
        print(f"[{i}/{len(jobs)}] seed {seed} {conv} {ev.label}: RMS_x {metrics['rms_x']:.3f} m, trained in "
              f"{train_s:.0f} s, {train_cpu_s:.0f} CPU s ({time.perf_counter() - t0:.0f} s so far)", flush=True)
        text, summary = report(args, seeds, results)
        results["summary"] = summary
        results["total_s"] = round(time.perf_counter() - t0, 1)
        (work / "results.json").write_text(json.dumps(results, indent=1, default=str), encoding="utf-8")
        (work / "table.md").write_text(text + "\n", encoding="utf-8")
    text, _ = report(args, seeds, results)
    text += f"\nTotal {time.perf_counter() - t0:.0f} s (data and training).\n"
    (work / "table.md").write_text(text, encoding="utf-8")
    (work / "table.txt").write_text(text, encoding="utf-8")
    print("\n" + text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
