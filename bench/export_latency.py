"""Latency of an exported policy: torch eager vs onnxruntime fp32 vs onnxruntime int8, same inputs and threads.

    python bench/export_latency.py --config resnet18_224 --threads 2
    python bench/export_latency.py --config tiny --int8-study      # also time every int8 recipe

Builds an untrained policy from the named config (or takes --ckpt), exports it with nr3d-export's library
function (verified), calibrates int8 on a small synthetic LeRobot dataset at the model's input size (or on
--data's frames), then times
batch-1 inference. Also times a large fp32 matmul to give the attainable GFLOP/s of this machine, and counts the
graph's FLOPs (Conv/MatMul/Gemm from onnx shape inference). Prints ONE JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import torch
from nr3d_export.onnx_export import ExportOptions, dataset_feeds, export_checkpoint
from nr3d_export.onnx_graph import count_flops
from nr3d_export.onnx_verify import make_session
from nr3d_export.quantize import DEFAULT_RECIPE, SENSITIVE_PATTERNS, Int8Recipe, action_error, quantize

# The study's recipes are named for full-range (8-bit) weights unless the name says 7-bit ("_rr",
# "reduce_range"): they set reduce_range=False explicitly, since Int8Recipe's default is 7-bit.
_QDQ_S8 = {"quant_format": "qdq", "activation": "s8", "reduce_range": False}
_QDQ_U8 = {"quant_format": "qdq", "reduce_range": False}
STUDY: tuple[Int8Recipe, ...] = (
    # the naive pass the issue warns about: every op, per-tensor, s8 activations, no exclusions, no pre-processing
    Int8Recipe(
        "qdq_all_ops_pertensor_s8",
        op_types=None,
        per_channel=False,
        exclude_patterns=(),
        preprocess=False,
        **_QDQ_S8,
    ),
    Int8Recipe("qdq_cmg_pc_s8", **_QDQ_S8),
    Int8Recipe("qdq_cmg_pc_s8_noexcl", exclude_patterns=(), **_QDQ_S8),
    Int8Recipe("qdq_cmg_pc_s8_excl_stem", exclude_first_conv=True, **_QDQ_S8),
    Int8Recipe(
        "qdq_cmg_pc_s8_no_depthnet", exclude_patterns=(r"/depth_net/", *SENSITIVE_PATTERNS), **_QDQ_S8
    ),
    Int8Recipe("qdq_conv_only_pc_s8", op_types=("Conv",), **_QDQ_S8),
    Int8Recipe("qdq_cmg_pc_u8", **_QDQ_U8),
    Int8Recipe("qdq_cmg_pc_u8_noexcl", exclude_patterns=(), **_QDQ_U8),
    Int8Recipe("qdq_cmg_pc_u8_reduce_range", quant_format="qdq", reduce_range=True),
    Int8Recipe("qdq_cmg_pertensor_u8", per_channel=False, **_QDQ_U8),
    Int8Recipe("qdq_all_ops_pc_u8", op_types=None, **_QDQ_U8),
    Int8Recipe("qdq_cmg_pc_u8_no_preprocess", preprocess=False, **_QDQ_U8),
    DEFAULT_RECIPE,  # qop_cmg_pc_u8_rr: 7-bit weights
    Int8Recipe("qop_cmg_pc_u8", reduce_range=False),  # full-range weights: saturates without VNNI
    Int8Recipe("qop_all_ops_pc_u8", op_types=None, reduce_range=False),
    Int8Recipe("qop_conv_only_pc_u8_rr", op_types=("Conv",)),  # the transformer's MatMul/Gemm stay fp32
)


def interleaved(runners: dict, runs: int, warmup: int = 2) -> dict[str, list[float]]:
    """``runs`` rounds, each timing every runner once (ms)."""
    for fn in runners.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(runs):
        for k, fn in runners.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="tiny", help="named config (tiny, resnet18_224, tiny_diffusion, ...)")
    p.add_argument("--ckpt", type=Path, help="an existing checkpoint instead of an untrained policy")
    p.add_argument(
        "--data",
        type=Path,
        help="LeRobot dataset whose frames calibrate int8 and feed the timing (default: a small synthetic one;"
        " a --ckpt trained on another dataset needs its own, for the state names)",
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--calib-samples", type=int, default=16)
    p.add_argument("--int8-study", action="store_true", help="also quantise and time every recipe of STUDY")
    p.add_argument("--study-only", help="comma-separated recipe names: study only these")
    p.add_argument(
        "--no-spin",
        action="store_true",
        help="onnxruntime threads sleep when idle (pair with OMP_WAIT_POLICY=PASSIVE for torch) on a shared CPU",
    )
    args = p.parse_args(argv)
    if args.runs < 1 or args.calib_samples < 1:
        p.error(f"--runs and --calib-samples must be at least 1, got {args.runs} and {args.calib_samples}")
    if args.study_only is not None:
        if not args.int8_study:
            p.error("--study-only needs --int8-study")
        unknown = set(args.study_only.split(",")) - {r.name for r in STUDY}
        if unknown:
            p.error(f"--study-only: no such recipe {sorted(unknown)}; known: {[r.name for r in STUDY]}")

    from nr3d_export.checkpoint import save_checkpoint
    from nr3d_export.config import get_config
    from nr3d_export.data.synthetic import write_synthetic_dataset
    from nr3d_export.model.policy import build_policy

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    spin = not args.no_spin
    with tempfile.TemporaryDirectory(prefix="nr3d-bench-") as tmp:
        tmp = Path(tmp)
        if args.ckpt is None:
            cfg = get_config(args.config)
            cfg = dataclasses.replace(
                cfg, policy=dataclasses.replace(cfg.policy, action_kinds=("continuous",) * 5 + ("binary",))
            )
            ckpt = tmp / f"{args.config}.pt"
            save_checkpoint(ckpt, build_policy(cfg.policy).eval(), cfg)
        else:
            ckpt = args.ckpt
        t0 = time.perf_counter()
        res = export_checkpoint(
            ckpt,
            tmp / "model.onnx",
            ExportOptions(random_samples=2, threads=args.threads),
            log=lambda *_: None,
        )
        export_s = time.perf_counter() - t0
        spec = res.spec
        h, w = spec.cameras[0].height, spec.cameras[0].width
        data = args.data or write_synthetic_dataset(
            tmp / "data", episodes=2, frames=12, cameras=spec.camera_names, image_size=(h, w)
        )
        calib = dataset_feeds(data, spec, args.calib_samples)
        feeds = {k: v[:1] for k, v in calib[0].items()}  # one real observation, batch 1

        from nr3d_export.checkpoint import load_checkpoint

        policy = load_checkpoint(ckpt).policy.eval()
        tin = {k: torch.from_numpy(v) for k, v in feeds.items()}
        targs = (
            tin["images"],
            tin["intrinsics"],
            tin.get("state"),
            *([tin["noise"]] if "noise" in tin else []),
        )
        fp32 = res.onnx_path.read_bytes()
        sess = make_session(fp32, args.threads, spin)
        t_load = time.perf_counter()
        make_session(fp32, args.threads, spin)
        load_ms = (time.perf_counter() - t_load) * 1e3

        t0 = time.perf_counter()
        int8 = quantize(fp32, calib, DEFAULT_RECIPE, log=lambda *_: None)
        quant_s = time.perf_counter() - t0
        s8 = make_session(int8, args.threads, spin)
        err = action_error(fp32, int8, calib, spec.action_kinds)

        def run_torch() -> None:
            with torch.inference_mode():
                policy(*targs)

        mm_a, mm_b = torch.randn(2048, 2048), torch.randn(2048, 2048)
        runners = {
            "torch": run_torch,
            "ort": lambda: sess.run(None, feeds),
            "int8": lambda: s8.run(None, feeds),
            "matmul": lambda: torch.mm(mm_a, mm_b),
        }
        study = {}
        if args.int8_study:
            only = set(args.study_only.split(",")) if args.study_only else None
            for r in STUDY:
                if only is not None and r.name not in only:
                    continue
                try:
                    q = quantize(fp32, calib, r, log=lambda *_: None)
                    sq = make_session(q, args.threads, spin)
                    e = action_error(fp32, q, calib, spec.action_kinds)
                    study[r.name] = {"action_error_max": e["max"], "binary_flip_rate": e["binary_flip_rate"]}
                    runners[f"study:{r.name}"] = lambda sq=sq: sq.run(None, feeds)
                except Exception as ex:  # a recipe the quantiser rejects is a result too
                    study[r.name] = {"error": f"{type(ex).__name__}: {ex}"[:200]}
        # interleaved rounds (one run of each per round): a load change on the shared machine hits every
        # contender alike, so the ratios stay meaningful even when the absolute times drift
        times = interleaved(runners, args.runs)
        med = {k: float(np.median(v)) for k, v in times.items()}
        for name in study:
            if f"study:{name}" in med:
                study[name]["ms_p50"] = med[f"study:{name}"]
                study[name]["speedup_vs_fp32"] = med["ort"] / med[f"study:{name}"]

        flops = count_flops(onnx.load_from_string(fp32), batch=1)
        mm = 2.0 * 2048**3 / (med["matmul"] / 1e3) / 1e9
        t50, o50, i50 = med["torch"], med["ort"], med["int8"]
        ort_ms = times["ort"]
        out = {
            "config": args.config if args.ckpt is None else str(args.ckpt),
            "head": spec.head,
            "threads": args.threads,
            "spin": spin,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            "load_avg_1min": os.getloadavg()[0],
            "batch": 1,
            "torch_ms_p50": t50,
            "ort_ms_p50": o50,
            "ort_ms_p99": float(np.percentile(ort_ms, 99)),
            "int8_ms_p50": i50,
            "speedup_ort_vs_torch": t50 / o50,
            "speedup_int8_vs_ort": o50 / i50,
            "model_gflops": flops / 1e9,
            "ort_gflops_per_s": flops / 1e9 / (o50 / 1e3),
            "int8_effective_gflops_per_s": flops / 1e9 / (i50 / 1e3),
            "matmul_gflops_per_s": mm,
            "ort_fraction_of_matmul": flops / 1e9 / (o50 / 1e3) / mm,
            "int8_action_error": err["max"],
            "int8_action_error_mean": err["mean"],
            "int8_binary_flip_rate": err["binary_flip_rate"],
            "int8_recipe": DEFAULT_RECIPE.name,
            "parity_max_abs_error": max(r.max_abs_error for r in res.parity),
            "export_s": export_s,
            "quantize_s": quant_s,
            "ort_load_ms": load_ms,
            "onnx_mb": len(fp32) / 1e6,
            "int8_mb": len(int8) / 1e6,
            **({"int8_study": study} if study else {}),
        }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
