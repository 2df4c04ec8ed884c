"""A Triton Inference Server model repository for an exported policy: ``<root>/<name>/config.pbtxt`` and
``<root>/<name>/1/model.onnx``.

Triton's batching axis is implicit: with ``max_batch_size > 0`` the ``dims`` in config.pbtxt leave out the leading
batch axis, which the graph declares dynamic (``B``). Dynamic batching groups requests from several robots into one
run. The repository is built in a temp directory beside the target and renamed into place (atomic: a failure
leaves the old model, or none).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import onnx
from onnx import TensorProto

from nr3d_serve.errors import ConfigError, ExportError

from .fileio import make_temp_dir

_TRITON_TYPES = {
    TensorProto.UINT8: "TYPE_UINT8",
    TensorProto.FLOAT: "TYPE_FP32",
    TensorProto.INT64: "TYPE_INT64",
    TensorProto.INT32: "TYPE_INT32",
    TensorProto.BOOL: "TYPE_BOOL",
    TensorProto.FLOAT16: "TYPE_FP16",
}


def _tensor_entries(values: Sequence[onnx.ValueInfoProto], kind: str) -> str:
    parts = []
    for vi in values:
        tt = vi.type.tensor_type
        if tt.elem_type not in _TRITON_TYPES:
            raise ExportError(f"Triton: {kind} {vi.name!r} has an unsupported element type {tt.elem_type}")
        dims = [d.dim_value if d.HasField("dim_value") else -1 for d in tt.shape.dim]
        if not dims or dims[0] != -1:
            raise ExportError(f"Triton: {kind} {vi.name!r} has no dynamic batch axis (dims {dims})")
        parts.append(
            f'  {{\n    name: "{vi.name}"\n    data_type: {_TRITON_TYPES[tt.elem_type]}\n'
            f"    dims: [ {', '.join(str(d) for d in dims[1:])} ]\n  }}"
        )
    return ",\n".join(parts)


def triton_config(
    model: onnx.ModelProto, name: str, max_batch_size: int = 8, max_queue_delay_us: int = 2000
) -> str:
    """The config.pbtxt text for ``model`` (inputs and outputs read from its graph)."""
    inits = {i.name for i in model.graph.initializer}
    inputs = [i for i in model.graph.input if i.name not in inits]
    return (
        f'name: "{name}"\n'
        'backend: "onnxruntime"\n'
        f"max_batch_size: {max_batch_size}\n"
        f"input [\n{_tensor_entries(inputs, 'input')}\n]\n"
        f"output [\n{_tensor_entries(model.graph.output, 'output')}\n]\n"
        "dynamic_batching {\n"
        f"  max_queue_delay_microseconds: {max_queue_delay_us}\n"
        "}\n"
        "instance_group [\n  {\n    count: 1\n    kind: KIND_CPU\n  }\n]\n"
    )


def write_triton_repository(
    root: str | Path, name: str, model_bytes: bytes, *, max_batch_size: int = 8, version: int = 1
) -> Path:
    """Write ``root/name/{config.pbtxt, <version>/model.onnx}``, replacing an existing ``root/name``."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ConfigError(f"Triton model name must be letters, digits, '_', '.', '-'; got {name!r}")
    if max_batch_size < 1:
        raise ConfigError(f"Triton max_batch_size must be >= 1, got {max_batch_size}")
    model = onnx.load_from_string(model_bytes)
    config = triton_config(model, name, max_batch_size)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    target = root / name
    tmp = make_temp_dir(root, prefix=f".{name}.")
    try:
        (tmp / str(version)).mkdir()
        (tmp / str(version) / "model.onnx").write_bytes(model_bytes)
        (tmp / "config.pbtxt").write_text(config)
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{name}.old.", dir=root))
            os.replace(target, old / name)
            os.replace(tmp, target)
            shutil.rmtree(old)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target
