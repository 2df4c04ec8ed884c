"""Training-step cost of nr3d configs: seconds per optimisation step and peak memory. Prints ONE JSON object.

    python bench/train_step.py                       # tiny (batch 8) and paper (batch 2) on CPU
    python bench/train_step.py --configs tiny --steps 20 --device cuda

Each config runs in its own subprocess so that peak RSS (resource.getrusage) belongs to that config alone. A step
is the trainer's: batch gather from a decoded synthetic LeRobot dataset, policy.loss, backward, grad clipping,
AdamW. The median over ``--steps`` timed steps after ``--warmup`` untimed ones is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_BATCH = {"tiny": 8, "tiny_diffusion": 8, "resnet18_224": 4, "paper": 2}
DEFAULT_STEPS = {"tiny": 20, "tiny_diffusion": 20, "resnet18_224": 5, "paper": 3}


def measure(config: str, batch_size: int, steps: int, warmup: int, device: str, threads: int) -> dict:
    import torch
    from nr3d_export.config import get_config
    from nr3d_export.data.lerobot import LeRobotDataset
    from nr3d_export.data.stats import compute_stats
    from nr3d_export.data.synthetic import write_synthetic_dataset
    from nr3d_export.data.torch_dataset import BCDataset, stats_to_torch
    from nr3d_export.model.policy import build_policy
    from nr3d_export.train import fit_config_to_dataset, resolve_device

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dev = resolve_device(device)
    with tempfile.TemporaryDirectory() as tmp:
        ds = LeRobotDataset(
            write_synthetic_dataset(Path(tmp) / "ds", episodes=2, frames=30, image_size=(96, 128))
        )
        cfg = fit_config_to_dataset(get_config(config, batch_size=batch_size), ds)
        data = BCDataset(ds, cfg.policy, ds.intrinsics)
        policy = build_policy(cfg.policy, stats_to_torch(compute_stats(ds))).to(dev).train()
        opt = torch.optim.AdamW(policy.parameter_groups(cfg.train))
        gen = torch.Generator().manual_seed(0)
        times = []
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            batch = {
                k: v.to(dev)
                for k, v in data.batch(torch.randint(len(data), (batch_size,), generator=gen)).items()
            }
            loss, _ = policy.loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.train.grad_clip)
            opt.step()
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            if i >= warmup:
                times.append(time.perf_counter() - t0)
        p = cfg.policy
        return {
            "config": config,
            "backbone": p.backbone,
            "head": p.head,
            "fusion": p.fusion,
            "image_size": list(p.image_size),
            "cameras": len(p.cameras),
            "chunk_size": p.chunk_size,
            "batch_size": batch_size,
            "params_m": round(sum(x.numel() for x in policy.parameters()) / 1e6, 3),
            "timed_steps": steps,
            "warmup_steps": warmup,
            "s_per_step_median": round(statistics.median(times), 4),
            "s_per_step_min": round(min(times), 4),
            "samples_per_s": round(batch_size / statistics.median(times), 2),
            "final_loss": round(float(loss.detach()), 4),
            # Linux reports ru_maxrss in KiB
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "cuda_max_memory_mb": (
                round(torch.cuda.max_memory_allocated(dev) / 2**20, 1) if dev.type == "cuda" else None
            ),
            "device": str(dev),
            "torch_threads": torch.get_num_threads(),
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="tiny,paper", help="comma-separated preset names")
    ap.add_argument("--batch-size", type=int, help="override the per-config default (tiny 8, paper 2)")
    ap.add_argument("--steps", type=int, help="timed steps (default: tiny 20, paper 3)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one config in this process
    args = ap.parse_args(argv)
    for flag, value in (("--batch-size", args.batch_size), ("--steps", args.steps)):
        if value is not None and value < 1:  # 0 would silently fall back to the per-config default
            ap.error(f"{flag} must be at least 1, got {value}")
    if args.warmup < 0 or args.threads < 1:
        ap.error(f"--warmup must be >= 0 and --threads >= 1, got {args.warmup} and {args.threads}")
    if args.one:
        bs = args.batch_size or DEFAULT_BATCH.get(args.one, 4)
        steps = args.steps or DEFAULT_STEPS.get(args.one, 5)
        print(json.dumps(measure(args.one, bs, steps, args.warmup, args.device, args.threads)))
        return 0
    results = {}
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        cmd = [sys.executable, __file__, "--one", name, "--warmup", str(args.warmup), "--device", args.device]
        cmd += ["--threads", str(args.threads)]
        if args.batch_size:
            cmd += ["--batch-size", str(args.batch_size)]
        if args.steps:
            cmd += ["--steps", str(args.steps)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            results[name] = {
                "error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"
            }
        else:
            results[name] = json.loads(proc.stdout.strip().splitlines()[-1])
    import torch

    print(
        json.dumps(
            {
                "bench": "train_step",
                "torch": torch.__version__,
                "cpu_count": os.cpu_count(),
                "load_avg_1m": round(os.getloadavg()[0], 2),
                "results": results,
            }
        )
    )
    return 0 if all("error" not in r for r in results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
