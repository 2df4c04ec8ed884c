"""Contract-conforming ONNX policies built with onnx.helper: the service tested against the contract itself.

``images`` uint8 (B, N, H, W, 3), ``intrinsics`` (B, N, 3, 3), ``state`` (B, S), diffusion: ``noise`` (B, T, A)
-> ``actions`` (B, T, A). The output depends on every input (mean colour per camera, intrinsics, state, noise),
so a test notices a dropped camera, unscaled intrinsics or a wrong batch row. ``trunk=True`` adds a
ResNet-18-sized convolution stack (about 1.8 GMAC per camera at 224x224) for realistic serving benchmarks.
Also used by bench/serve_latency.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def spec_dict(
    cameras: tuple[str, ...], height: int, width: int, chunk: int, head: str, state_dim: int, **extra: object
) -> dict:
    names = [f"{j}.pos" for j in JOINTS]
    return {
        "format_version": 1,
        "cameras": [{"name": c, "height": height, "width": width} for c in cameras],
        "state_names": names[:state_dim],
        "action_names": names,
        "action_kinds": ["continuous"] * 6,
        "chunk_size": chunk,
        "fps": 30.0,
        "head": head,
        "intrinsics_required": bool(extra.pop("intrinsics_required", True)),
        "model_id": str(extra.pop("model_id", f"contract-{head}")),
        "extra": dict(extra),
    }


def build_contract_model(
    path: str | Path,
    *,
    head: str = "act",
    cameras: tuple[str, ...] = ("front", "wrist"),
    height: int = 32,
    width: int = 32,
    chunk: int = 4,
    state_dim: int = 6,
    trunk: bool = False,
    seed: int = 0,
    **extra: object,
) -> Path:
    """Write the model to ``path`` and return it."""
    rng = np.random.default_rng(seed)
    n, a = len(cameras), 6
    nodes, inits = [], []

    def const(name: str, arr: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    nodes.append(helper.make_node("Cast", ["images"], ["img_f"], to=TensorProto.FLOAT))
    nodes.append(
        helper.make_node("Mul", ["img_f", const("inv255", np.array(1 / 255, np.float32))], ["img_n"])
    )
    if trunk:
        # (B, N, H, W, 3) -> (B*N, 3, H, W) -> conv stack -> (B*N, C) -> (B, N*C)
        nodes.append(
            helper.make_node(
                "Reshape", ["img_n", const("s_bn", np.array([-1, height, width, 3], np.int64))], ["x0"]
            )
        )
        nodes.append(helper.make_node("Transpose", ["x0"], ["x"], perm=[0, 3, 1, 2]))
        cur, cin, k = "x", 3, 0

        def conv(cur: str, cin: int, cout: int, ks: int, stride: int) -> str:
            nonlocal k
            k += 1
            w = (rng.standard_normal((cout, cin, ks, ks)) * np.sqrt(2.0 / (cin * ks * ks))).astype(np.float32)
            nodes.append(
                helper.make_node(
                    "Conv",
                    [cur, const(f"w{k}", w), const(f"b{k}", np.zeros(cout, np.float32))],
                    [f"c{k}"],
                    kernel_shape=[ks, ks],
                    strides=[stride, stride],
                    pads=[ks // 2] * 4,
                )
            )
            nodes.append(helper.make_node("Relu", [f"c{k}"], [f"r{k}"]))
            return f"r{k}"

        cur = conv(cur, cin, 64, 7, 2)
        nodes.append(
            helper.make_node("MaxPool", [cur], ["mp"], kernel_shape=[3, 3], strides=[2, 2], pads=[1] * 4)
        )
        cur, cin = "mp", 64
        for stage, cout in enumerate((64, 128, 256, 512)):
            for j in range(4):
                cur = conv(cur, cin, cout, 3, 2 if (j == 0 and stage > 0) else 1)
                cin = cout
        nodes.append(helper.make_node("GlobalAveragePool", [cur], ["gap"]))
        nodes.append(
            helper.make_node(
                "Reshape", ["gap", const("s_feat", np.array([-1, n * cin], np.int64))], ["feat_img"]
            )
        )
        f_img = n * cin
    else:
        nodes.append(
            helper.make_node("ReduceMean", ["img_n"], ["mean"], axes=[2, 3], keepdims=0)
        )  # (B, N, 3)
        nodes.append(
            helper.make_node("Reshape", ["mean", const("s_img", np.array([0, -1], np.int64))], ["feat_img"])
        )
        f_img = n * 3
    nodes.append(
        helper.make_node("Reshape", ["intrinsics", const("s_k", np.array([0, -1], np.int64))], ["k_flat"])
    )
    nodes.append(
        helper.make_node("Mul", ["k_flat", const("k_scale", np.array(0.01, np.float32))], ["feat_k"])
    )
    parts, f = ["feat_img", "feat_k"], f_img + n * 9
    if state_dim:
        parts.append("state")
        f += state_dim
    nodes.append(helper.make_node("Concat", parts, ["feat"], axis=1))  # (B, F)
    w = rng.standard_normal((f, chunk * a)).astype(np.float32) * 0.5
    nodes.append(helper.make_node("MatMul", ["feat", const("W", w)], ["mm"]))
    nodes.append(
        helper.make_node(
            "Add", ["mm", const("bias", rng.standard_normal(chunk * a).astype(np.float32))], ["lin"]
        )
    )
    out = "actions" if head == "act" else "act0"
    nodes.append(
        helper.make_node("Reshape", ["lin", const("s_out", np.array([-1, chunk, a], np.int64))], [out])
    )
    inputs = [
        helper.make_tensor_value_info("images", TensorProto.UINT8, ["B", n, height, width, 3]),
        helper.make_tensor_value_info("intrinsics", TensorProto.FLOAT, ["B", n, 3, 3]),
    ]
    if state_dim:
        inputs.append(helper.make_tensor_value_info("state", TensorProto.FLOAT, ["B", state_dim]))
    if head == "diffusion":
        inputs.append(helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["B", chunk, a]))
        nodes.append(helper.make_node("Mul", ["noise", const("nscale", np.array(0.1, np.float32))], ["nz"]))
        nodes.append(helper.make_node("Add", ["act0", "nz"], ["actions"]))
    outputs = [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["B", chunk, a])]
    graph = helper.make_graph(nodes, "nr3d_contract", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    spec = spec_dict(cameras, height, width, chunk, head, state_dim, **extra)
    helper.set_model_props(model, {"nr3d.format_version": "1", "nr3d.spec": json.dumps(spec)})
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def reference_actions(
    images: np.ndarray, intrinsics: np.ndarray, state: np.ndarray, path: str | Path
) -> np.ndarray:
    """What onnxruntime answers for one prepared request (B=1), run directly: the service must match it."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {"images": images[None], "intrinsics": intrinsics[None].astype(np.float32)}
    if "state" in {i.name for i in sess.get_inputs()}:
        feeds["state"] = state[None].astype(np.float32)
    return sess.run(["actions"], feeds)[0][0]
