"""GPU smoke run at the paper's scale: training steps per second and peak GPU memory of PAC-Net and the CNN.

    python benchmarks/gpu_smoke.py [--models pacnet,cnn] [--batch-size 32] [--image-size 128] [--window 128]
                                   [--warmup 32] [--backbone-width 64] [--steps 10] [--amp] [--out FILE.json]
    python benchmarks/gpu_smoke.py --device cpu --steps 2 --batch-size 2 --image-size 32 --window 8 \\
                                   --warmup 2 --backbone-width 8          # dry run of this script, no GPU

For each model: builds it with ``model.build_model`` (the official-convention defaults; PAC-Net with warm-up
``--warmup``; ResNet widths ``--backbone-width``, 64 = torchvision's, the paper's), AdamW at the paper's
learning rate, and runs ``--warm-steps`` untimed then ``--steps`` timed optimizer steps of the project's training
step (``model.train.predict`` + ``model.train.tracking_loss``, loss x + 500 v) on one fixed batch of random frames
(B, T', 3, H, W) in [0, 1] already on the device: the data loader is not measured. Reports per model: seconds per
step (median of the timed steps), steps/s, frames/s, peak allocated and reserved GPU memory (torch's
``max_memory_allocated`` / ``max_memory_reserved``); a model that runs out of GPU memory at the requested batch is
reported as such and retried at half the batch until one fits (``--no-halving``: not retried), then the next
model runs. Each model stops after ``--max-seconds`` (default 240 s) of timed steps, so the
default two models fit in 10 minutes with start-up.

With ``--device cuda`` (the default) and no CUDA device it refuses with one line and exit code 2 before building
anything. Exit code 1 if some model did not fit at the requested batch size.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MODELS = ("pacnet", "cnn", "cnet", "pnet")
GIB = 1024**3


def check_device(device: str) -> str | None:
    """-> None if ``device`` can run, else the reason (one line)."""
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        return (f"no CUDA device (torch {torch.__version__}, built with CUDA {torch.version.cuda or 'none'}): "
                "run this on a GPU machine, or pass --device cpu with a tiny scale for a dry run")
    if device.startswith("cuda:") and int(device[5:]) >= torch.cuda.device_count():
        return f"{device}: only {torch.cuda.device_count()} CUDA device(s)"
    return None


def model_options(name: str, args: argparse.Namespace) -> dict[str, Any]:
    """Model name -> build_model options at the requested scale (conventions left at their defaults)."""
    options: dict[str, Any] = {"hidden": args.hidden, "backbone_width": args.backbone_width}
    if name in ("pacnet", "cnet"):
        options["warmup"] = args.warmup
    return options


def time_model(name: str, args: argparse.Namespace, batch_size: int) -> dict[str, Any]:
    """Build, then time ``args.steps`` training steps of model ``name`` at ``batch_size`` -> its numbers (or its
    error)."""
    import torch

    from model import build_model
    from model.train import model_warmup, predict, tracking_loss

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    torch.manual_seed(0)
    options = model_options(name, args)
    out: dict[str, Any] = {"model": name, "options": options, "batch_size": batch_size}
    try:
        net = build_model(name, **options).to(device).train()
        out["parameters"] = sum(p.numel() for p in net.parameters())
        warmup = model_warmup(net)
        optimizer = torch.optim.AdamW(net.parameters(), lr=3e-4, weight_decay=2e-3)
        g = torch.Generator(device="cpu").manual_seed(0)
        shape = (batch_size, args.window, 3, args.image_size, args.image_size)
        frames = torch.rand(shape, generator=g).to(device)
        route = torch.rand((batch_size, args.window, 2), generator=g).to(device)
        if cuda:
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)

        def step() -> float:
            t = time.perf_counter()
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.amp and cuda):
                pred = predict(net, frames, route)
            loss, _, _ = tracking_loss(pred.float(), route[:, warmup:], 500.0)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if cuda:
                torch.cuda.synchronize(device)
            return time.perf_counter() - t

        out["first_step_s"] = round(step(), 3)
        for _ in range(max(0, args.warm_steps - 1)):
            step()
        times: list[float] = []
        start = time.perf_counter()
        while len(times) < args.steps and time.perf_counter() - start < args.max_seconds:
            times.append(step())
        s = statistics.median(times)
        out.update({"steps": len(times), "s_per_step": round(s, 4), "steps_per_s": round(1 / s, 3),
                    "frames_per_s": round(batch_size * args.window / s, 1)})
        if cuda:
            out["peak_allocated_gib"] = round(torch.cuda.max_memory_allocated(device) / GIB, 2)
            out["peak_reserved_gib"] = round(torch.cuda.max_memory_reserved(device) / GIB, 2)
    except torch.cuda.OutOfMemoryError as exc:
        out["error"] = f"out of GPU memory at batch {batch_size}: {str(exc).splitlines()[0]}"
    return out  # the model, its optimizer and the batch go with this frame; main() then empties the cache


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="pacnet,cnn", help=f"comma-separated, some of {', '.join(MODELS)}")
    p.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (cpu: a dry run of the script)")
    p.add_argument("--batch-size", type=int, default=32, help="clips per step (the paper's: 32)")
    p.add_argument("--image-size", type=int, default=128, help="pixels square (the paper's: 128)")
    p.add_argument("--window", type=int, default=128, help="T', frames per clip, warm-up included (128)")
    p.add_argument("--warmup", type=int, default=32, help="W of PAC-Net and C-Net (32)")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--backbone-width", type=int, default=64, help="ResNet channels of the first stage (64)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per model")
    p.add_argument("--warm-steps", type=int, default=2, help="untimed steps first (cuDNN autotuning, caches)")
    p.add_argument("--max-seconds", type=float, default=240.0, help="stop a model's timed steps after this")
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast (the trainer's run.amp)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (--device cpu)")
    p.add_argument("--no-halving", action="store_true",
                   help="on running out of memory, do not retry at half the batch")
    p.add_argument("--out", type=Path, help="also write the numbers to this JSON file")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.models.split(",") if n.strip()]
    bad = [n for n in names if n not in MODELS]
    if bad or not names:
        p.error(f"--models: unknown {', '.join(bad) or '(none given)'} (expected some of {', '.join(MODELS)})")
    if args.steps < 1 or args.batch_size < 1 or args.window <= args.warmup:
        p.error("--steps and --batch-size must be >= 1 and --window greater than --warmup")

    import torch

    reason = check_device(args.device)
    if reason:
        print(f"gpu_smoke: error: {reason}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda"):
        torch.backends.cudnn.benchmark = True
        props = torch.cuda.get_device_properties(torch.device(args.device))
        where = f"{props.name}, {props.total_memory / GIB:.0f} GiB"
    else:
        where = f"CPU, {args.threads} threads"
    print(f"{where}; torch {torch.__version__}; batch {args.batch_size} x {args.window} frames of "
          f"{args.image_size} px, width {args.backbone_width}, amp {args.amp}", flush=True)
    t0 = time.perf_counter()
    results = []
    failed = False
    for name in names:
        batch = args.batch_size
        while True:
            r = time_model(name, args, batch)
            if args.device.startswith("cuda"):
                torch.cuda.empty_cache()  # the next try starts from an empty pool
            results.append(r)
            if "error" not in r:
                break
            failed = True
            print(f"{name}: {r['error']}", flush=True)
            if args.no_halving or batch == 1:
                break
            batch //= 2  # the largest batch that fits says how far from the paper's setting one GPU is
            print(f"{name}: trying batch {batch}", flush=True)
        if "error" in r:
            continue
        mem = (f", peak {r['peak_allocated_gib']} GiB allocated / {r['peak_reserved_gib']} GiB reserved"
               if "peak_allocated_gib" in r else "")
        print(f"{name}: batch {r['batch_size']}, {r['parameters'] / 1e6:.2f} M parameters, "
              f"first step {r['first_step_s']} s, "
              f"{r['s_per_step']} s/step (median of {r['steps']}), {r['steps_per_s']} steps/s, "
              f"{r['frames_per_s']} frames/s{mem}", flush=True)
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"device": where, "torch": torch.__version__,
                                        "args": {k: str(v) for k, v in vars(args).items()},
                                        "results": results}, indent=1), encoding="utf-8")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
