"""Graph plumbing for the exporter: torch modules -> ONNX pieces, and pieces spliced into one policy graph.

The diffusion policy is exported as ONE file without unrolling its sampler (docs/export.md):

    images, intrinsics, state --[encoder graph]--> cond (B, D)
    noise = x_T (B, T, A) --[Loop over K DDIM steps; body = ONE exported denoise_step]--> x_0 (B, T, A)
    x_0 --[unnormalise graph]--> actions (B, T, A) robot units

Each piece is exported separately with ``torch.onnx.export`` and spliced here with ``onnx.helper``: the pieces'
tensor names get a prefix so they cannot collide, their initializers (weights, the alpha tables) move to the main
graph, and the Loop body refers to them and to ``cond`` through the outer scope, as ONNX allows.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from nr3d_serve.errors import ExportError

# Opset 17: the newest opset the TorchScript-based exporter covers fully, with LayerNormalization as one op, and
# supported by every onnxruntime >= 1.14 (so by Triton's ORT backend and the quantiser). See docs/export.md.
DEFAULT_OPSET = 17
BATCH_DIM = "B"


def torch_to_onnx(
    module: torch.nn.Module,
    args: tuple[torch.Tensor, ...],
    input_names: Sequence[str],
    output_names: Sequence[str],
    *,
    opset: int = DEFAULT_OPSET,
    batch_axes: dict[str, int] | None = None,
) -> onnx.ModelProto:
    """Export ``module(*args)`` with the TorchScript-based exporter (``dynamo=False``) into an in-memory model.

    ``batch_axes`` maps input/output names to their batch axis; by default axis 0 of every input and output
    that has at least one dimension is the dynamic axis ``B``.
    """
    if batch_axes is None:
        batch_axes = {n: 0 for n, a in zip(input_names, args, strict=True) if a.dim() > 0}
        batch_axes.update({n: 0 for n in output_names})
    # the exporter restores each module's training flag afterwards: a wrapper left in train mode would switch the
    # wrapped policy's dropout back on for everything that runs after the export
    module.eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # the legacy exporter warns that it is legacy; it is the one that exports this model reliably and fast
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                module,
                args,
                buf,
                dynamo=False,
                opset_version=opset,
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_axes={n: {ax: BATCH_DIM} for n, ax in batch_axes.items()},
                do_constant_folding=True,
            )
        except Exception as e:  # torch raises many types; the user needs the module and the cause
            raise ExportError(
                f"torch.onnx.export of {type(module).__name__} failed: {type(e).__name__}: {e}"
            ) from e
    return onnx.load_from_string(buf.getvalue())


def _rename_graph(
    graph: onnx.GraphProto, prefix: str, bind: dict[str, str]
) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto]]:
    """Copies of ``graph``'s nodes and initializers, every tensor renamed ``prefix + name`` except ``bind``'s keys,
    which are renamed to their values (how a piece's inputs and outputs are wired to the host graph)."""

    def rn(name: str) -> str:
        if not name:
            return name  # an omitted optional input stays omitted
        return bind.get(name, prefix + name)

    nodes = []
    for node in graph.node:
        new = onnx.NodeProto()
        new.CopyFrom(node)
        if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for a in new.attribute):
            raise ExportError(f"cannot splice node {node.name!r} ({node.op_type}): it holds a subgraph")
        new.name = prefix + node.name
        new.input[:] = [rn(x) for x in node.input]
        new.output[:] = [rn(x) for x in node.output]
        nodes.append(new)
    inits = []
    for init in graph.initializer:
        new = onnx.TensorProto()
        new.CopyFrom(init)
        new.name = rn(init.name)
        inits.append(new)
    return nodes, inits


def _io_names(graph: onnx.GraphProto) -> tuple[list[str], list[str]]:
    inits = {i.name for i in graph.initializer}
    return [i.name for i in graph.input if i.name not in inits], [o.name for o in graph.output]


def _value_info_like(vi: onnx.ValueInfoProto, name: str) -> onnx.ValueInfoProto:
    new = onnx.ValueInfoProto()
    new.CopyFrom(vi)
    new.name = name
    return new


def _model_like(template: onnx.ModelProto, graph: onnx.GraphProto) -> onnx.ModelProto:
    model = helper.make_model(graph, opset_imports=list(template.opset_import), producer_name="nr3d-export")
    model.ir_version = template.ir_version
    return model


def compose_diffusion(
    encoder: onnx.ModelProto,
    step: onnx.ModelProto,
    unnorm: onnx.ModelProto,
    n_steps: int,
) -> onnx.ModelProto:
    """One graph: encoder once, an ONNX ``Loop`` of ``n_steps`` iterations whose body is the step graph, then the
    unnormalisation.

    Piece interfaces (by position): encoder (obs inputs...) -> (cond); step (x_t, t_index, cond) -> (x_prev), where
    ``t_index`` is the 0-based DDIM iteration (the Loop's iteration counter is fed straight in); unnorm (a_norm) ->
    (actions). The main graph's inputs are the encoder's plus ``noise`` (x_T, the step's x input type).
    """
    if n_steps < 1:
        raise ExportError(f"diffusion export needs at least one DDIM step, got {n_steps}")
    enc_in, enc_out = _io_names(encoder.graph)
    step_in, step_out = _io_names(step.graph)
    un_in, un_out = _io_names(unnorm.graph)
    if len(enc_out) != 1 or len(step_in) != 3 or len(step_out) != 1 or len(un_in) != 1 or len(un_out) != 1:
        raise ExportError(
            f"diffusion pieces have unexpected interfaces: encoder outputs {enc_out}, step inputs {step_in} ->"
            f" {step_out}, unnormalise {un_in} -> {un_out}; expected (obs...)->cond, (x_t, t_index, cond)->x_prev,"
            " (a_norm)->actions"
        )
    if step_in[1] not in {x for n in step.graph.node for x in n.input}:
        raise ExportError(
            "the exported denoise_step does not use its step-index input: the schedule was frozen at export"
            " time (the model must index its alpha tables with the tensor t_index)"
        )
    x_name, t_name, c_name = step_in
    cond, x_t, x_0 = "enc/" + enc_out[0], "noise", "loop/x_0"

    enc_nodes, enc_inits = _rename_graph(encoder.graph, "enc/", {n: n for n in enc_in} | {enc_out[0]: cond})
    # body tensors: iteration counter, loop condition, carried x; the step's cond comes from the outer scope
    it, c_in, x_in, c_out, x_out = "loop/iter", "loop/cond_in", "loop/x_in", "loop/cond_out", "loop/x_out"
    t_dtype = next(i for i in step.graph.input if i.name == t_name).type.tensor_type.elem_type
    body_nodes = []
    if t_dtype == TensorProto.INT64:
        t_src = it
    else:
        body_nodes.append(helper.make_node("Cast", [it], ["loop/t_cast"], to=t_dtype, name="loop/t_cast"))
        t_src = "loop/t_cast"
    step_nodes, step_inits = _rename_graph(
        step.graph, "step/", {x_name: x_in, t_name: t_src, c_name: cond, step_out[0]: x_out}
    )
    body_nodes += step_nodes
    body_nodes.append(helper.make_node("Identity", [c_in], [c_out], name="loop/cond_identity"))
    x_vi = next(i for i in step.graph.input if i.name == x_name)
    x_type = x_vi.type.tensor_type.elem_type
    body = helper.make_graph(
        body_nodes,
        "ddim_step",
        [
            helper.make_tensor_value_info(it, TensorProto.INT64, []),
            helper.make_tensor_value_info(c_in, TensorProto.BOOL, []),
            helper.make_tensor_value_info(x_in, x_type, None),
        ],
        [
            helper.make_tensor_value_info(c_out, TensorProto.BOOL, []),
            helper.make_tensor_value_info(x_out, x_type, None),
        ],
    )
    loop_consts = [
        numpy_helper.from_array(np.array(n_steps, dtype=np.int64), "loop/trip_count"),
        numpy_helper.from_array(np.array(True), "loop/cond_init"),
    ]
    loop = helper.make_node(
        "Loop", ["loop/trip_count", "loop/cond_init", x_t], [x_0], body=body, name="ddim_loop"
    )

    un_nodes, un_inits = _rename_graph(unnorm.graph, "unnorm/", {un_in[0]: x_0, un_out[0]: "actions"})
    enc_inputs = [i for i in encoder.graph.input if i.name in enc_in]
    out_vi = next(o for o in unnorm.graph.output if o.name == un_out[0])
    outputs = [_value_info_like(out_vi, "actions")]
    graph = helper.make_graph(
        [*enc_nodes, loop, *un_nodes],
        "nr3d_policy",
        [*enc_inputs, _value_info_like(x_vi, x_t)],
        outputs,
        initializer=[*enc_inits, *step_inits, *un_inits, *loop_consts],
    )
    return _model_like(encoder, graph)


def add_missing_input(model: onnx.ModelProto, name: str, elem_type: int, shape: Sequence[int | str]) -> None:
    """Declare a graph input no node reads (the exporter prunes unused inputs, the contract wants them)."""
    if name in {i.name for i in model.graph.input}:
        return
    model.graph.input.append(helper.make_tensor_value_info(name, elem_type, list(shape)))


# --- FLOPs of a graph (for the benchmark's GFLOP/s figures) -----------------------------------------------------


def _shape(vi: onnx.ValueInfoProto) -> list[int] | None:
    t = vi.type.tensor_type
    if not t.HasField("shape"):
        return None
    dims = [d.dim_value if d.HasField("dim_value") else -1 for d in t.shape.dim]
    return None if any(d < 0 for d in dims) else dims


def count_flops(model: onnx.ModelProto, batch: int = 1) -> float:
    """Multiply-add FLOPs (2 per MAC) of the Conv, MatMul and Gemm nodes, shapes from onnx shape inference with the
    batch axis fixed to ``batch``. Loop bodies count once per trip (their trip count must be a constant)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for vi in m.graph.input:
        for d in vi.type.tensor_type.shape.dim:
            if d.HasField("dim_param"):
                d.ClearField("dim_param")
                d.dim_value = batch
    m = onnx.shape_inference.infer_shapes(m, data_prop=True)
    return _graph_flops(m.graph, {})


def _graph_flops(graph: onnx.GraphProto, outer: dict[str, list[int] | None]) -> float:
    shapes = dict(outer)
    for coll in (graph.input, graph.value_info, graph.output):
        for vi in coll:
            shapes[vi.name] = _shape(vi)
    consts = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for i in graph.initializer:
        shapes[i.name] = list(i.dims)
    total = 0.0
    for node in graph.node:
        ins = [shapes.get(x) for x in node.input]
        out = shapes.get(node.output[0]) if node.output else None
        if node.op_type == "Conv" and ins[1] and out:
            w = ins[1]  # (Cout, Cin/groups, kh, kw)
            total += 2.0 * float(np.prod(out)) * float(np.prod(w[1:]))
        elif node.op_type in ("MatMul", "Gemm") and ins[0] and out:
            trans_a = next((a.i for a in node.attribute if a.name == "transA"), 0)
            k = ins[0][-2] if trans_a else ins[0][-1]
            total += 2.0 * float(np.prod(out)) * float(k)
        elif node.op_type == "Loop":
            trips = consts.get(node.input[0])
            body = next(a.g for a in node.attribute if a.name == "body")
            if trips is not None:
                total += float(trips) * _graph_flops(body, shapes)
    return total
