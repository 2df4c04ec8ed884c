"""Scripted-expert success rates through the CAN path, and MuJoCo render timings; prints ONE JSON object.

    python bench/sim_expert.py [--episodes 20] [--drive can|pd] [--split train|eval] [--sizes 64x80,96x128,240x320]

Per task: ``episodes`` seeded episodes (``episode_seed(split, i)``) of the scripted expert driving the arm through
Bridge -> python-can virtual bus -> SimMotorBank -> physics in lockstep, and the success rate. Render timings: ms
per frame per camera (RGB and depth) at each size, median over 30 renders after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

from nr3d_clients.sim.cli import parse_image_size
from nr3d_clients.sim.env import KochSim
from nr3d_clients.sim.recorder import CanDrive, PDDrive, run_expert_episode
from nr3d_clients.sim.tasks import TASKS, episode_seed


def success_rates(episodes: int, drive: str, split: str) -> dict:
    out = {}
    for task in TASKS:
        sim = KochSim(task, image_size=(32, 40))
        d = CanDrive(sim) if drive == "can" else PDDrive(sim)
        t0 = time.perf_counter()
        failed = []
        try:
            for i in range(episodes):
                seed = episode_seed(split, i)
                sim.reset(task, seed)
                if not run_expert_episode(sim, d):
                    failed.append(seed)
        finally:
            d.close()
            sim.close()
        out[task] = {
            "episodes": episodes,
            "successes": episodes - len(failed),
            "success_rate": round((episodes - len(failed)) / episodes, 3),
            "failed_seeds": failed,
            "wall_s_per_episode": round((time.perf_counter() - t0) / episodes, 2),
        }
    return out


def render_timings(sizes: list[tuple[int, int]], n: int = 30) -> dict:
    sim = KochSim("stack_cube")
    out = {}
    for h, w in sizes:
        row = {}
        for cam in ("front", "top"):
            for kind, fn in (("rgb", sim.render), ("depth", sim.render_depth)):
                fn(cam, h, w)  # warm-up: creates the renderer of this size
                ts = []
                for _ in range(n):
                    t = time.perf_counter()
                    fn(cam, h, w)
                    ts.append((time.perf_counter() - t) * 1e3)
                row[f"{cam}_{kind}_ms"] = round(statistics.median(ts), 2)
        out[f"{h}x{w}"] = row
    sim.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--drive", choices=("can", "pd"), default="can")
    p.add_argument("--split", choices=("train", "eval"), default="train")
    p.add_argument(
        "--sizes", type=lambda t: [parse_image_size(s) for s in t.split(",")], default="64x80,96x128,240x320"
    )
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be at least 1, got {a.episodes}")
    sizes = a.sizes
    result = {
        "bench": "sim_expert",
        "drive": a.drive,
        "split": a.split,
        "tasks": success_rates(a.episodes, a.drive, a.split),
        "render_ms": render_timings(sizes),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
