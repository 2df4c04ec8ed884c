"""``nr3d-sim``: the simulated Koch-style arm's command line (``record``, ``eval``, ``demo``; registered below).

nr3d-sim record --task stack_cube --episodes 50 --out data/stack [--seed 0] [--image-size 96x128]
                [--fov 45] [--cameras front,top] [--depth] [--png] [--drive can|pd] [--max-attempts N]
                [--overwrite] [--quiet]

Exit codes: 0 done, 1 fewer episodes saved than asked (record), 2 bad input, 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from nr3d_serve.errors import Nr3dError


def parse_image_size(text: str) -> tuple[int, int]:
    """``"96x128"`` -> (96, 128): height x width in pixels."""
    try:
        h, w = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size {text!r} is not HEIGHTxWIDTH, e.g. 96x128") from None
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"image size {text!r} must be positive")
    return h, w


def _record_arguments(p: argparse.ArgumentParser) -> None:
    from nr3d_clients.sim.recorder import DRIVES
    from nr3d_clients.sim.tasks import TASKS

    p.add_argument("--task", required=True, choices=sorted(TASKS), help="which task to demonstrate")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes to keep")
    p.add_argument("--out", type=Path, required=True, help="dataset directory to create (LeRobot v3)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the object layouts (training split)")
    p.add_argument("--image-size", type=parse_image_size, default=(96, 128), help="HxW of every camera")
    p.add_argument("--fov", type=float, default=None, help="vertical field of view (deg) of every camera")
    p.add_argument("--cameras", default="front,top", help="comma-separated sim cameras (front, top, side)")
    p.add_argument("--depth", action="store_true", help="also store ground-truth depth (metres) per camera")
    p.add_argument("--png", action="store_true", help="lossless PNG frames in parquet instead of mp4 video")
    p.add_argument("--drive", choices=DRIVES, default="can", help="can: bridge + CAN motors; pd: plain PD")
    p.add_argument("--max-attempts", type=int, default=None, help="give up after this many tries")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _record_run(args: argparse.Namespace) -> int:
    from nr3d_clients.sim.recorder import RecordConfig, record

    cfg = RecordConfig(
        task=args.task,
        episodes=args.episodes,
        out=args.out,
        seed=args.seed,
        image_size=args.image_size,
        fovy_deg=args.fov,
        cameras=tuple(c.strip() for c in args.cameras.split(",") if c.strip()),
        depth=args.depth,
        video=not args.png,
        drive=args.drive,
        max_attempts=args.max_attempts,
        overwrite=args.overwrite,
    )
    result = record(cfg, progress=not args.quiet)
    print(json.dumps({"task": cfg.task, **result.to_dict()}))
    return 0 if result.saved == cfg.episodes else 1


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    from nr3d_clients.sim.evaluate import add_arguments

    add_arguments(p)


def _eval_run(args: argparse.Namespace) -> int:
    from nr3d_clients.sim.evaluate import run_cli

    return run_cli(args)


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    from nr3d_clients.sim.demo import add_arguments

    add_arguments(p)


def _demo_run(args: argparse.Namespace) -> int:
    from nr3d_clients.sim.demo import run_cli

    return run_cli(args)


# Subcommand registry: name -> (help, add_arguments(parser), run(args) -> exit code).
COMMANDS: dict[
    str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]
] = {
    "record": (
        "record scripted-expert demonstrations as a LeRobot v3 dataset",
        _record_arguments,
        _record_run,
    ),
    "eval": (
        "closed-loop episodes of a served policy (Zenoh or HTTP) at unseen positions, in real time",
        _eval_arguments,
        _eval_run,
    ),
    "demo": (
        "quickstart: start the service with its default policy and let it drive the simulated arm over Zenoh",
        _demo_arguments,
        _demo_run,
    ),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nr3d-sim", description="The simulated Koch-style arm (MuJoCo).")
    sub = p.add_subparsers(dest="command", required=True)
    for name, (help_text, add_arguments, _) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command][2](args)
    except Nr3dError as e:
        print(f"nr3d-sim {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Ctrl-C: the commands' finally blocks have already closed the sim, the CAN bus and the service.
        note = " (a dataset is only written once recording completes: nothing was written to --out)"
        print(
            f"nr3d-sim {args.command}: interrupted{note if args.command == 'record' else ''}", file=sys.stderr
        )
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
