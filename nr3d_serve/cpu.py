"""What the CPU offers int8 inference (numpy-free, stdlib only): shared by the exporter, which records it with the
int8 figures, and the service, which warns when an int8 model's weights can saturate on this CPU."""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any


def cpu_int8_support(cpuinfo: str | Path = "/proc/cpuinfo") -> dict[str, Any]:
    """The CPU's name and whether it has the int8 dot-product instructions that make onnxruntime's u8s8 kernels
    fast and exact: ``vnni`` (AVX-512 VNNI or AVX-VNNI) and ``amx`` (AMX-INT8). Linux reads /proc/cpuinfo
    (``cpuinfo``: another file in its format); elsewhere both are False."""
    name, flags = "", set()
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            if line.startswith("model name") and not name:
                name = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return {
        "cpu": name or platform.processor() or platform.machine(),
        "vnni": bool(flags & {"avx512_vnni", "avx_vnni"}),
        "amx": "amx_int8" in flags,
    }


def int8_saturation_warning(extra: dict[str, Any], cpu: dict[str, Any] | None = None) -> str | None:
    """A warning when an int8 model (``extra["quantized"] == "int8"``, its recipe in ``extra["int8"]``) has
    full-range u8s8 weights and runs on an x86 CPU without VNNI, where onnxruntime adds pairs of products in
    16 bits with saturation (wrong actions at full speed); None otherwise. The fp32 file carries its int8
    sibling's figures under ``extra["int8"]`` too, but is not quantised: no warning for it."""
    if not isinstance(extra, dict) or extra.get("quantized") != "int8":
        return None
    i8 = extra.get("int8")
    recipe = i8.get("recipe") if isinstance(i8, dict) else None
    if not isinstance(recipe, dict) or recipe.get("reduce_range", True) or recipe.get("activation") != "u8":
        return None
    cpu = cpu or cpu_int8_support()
    if platform.machine().lower() not in ("x86_64", "amd64") or cpu["vnni"] or cpu["amx"]:
        return None
    return (
        f"this int8 model has full-range int8 weights (recipe {recipe.get('name')!r}) and this CPU"
        f" ({cpu['cpu']}) has no VNNI: onnxruntime's u8s8 kernels can saturate and return wrong actions."
        " Re-export with nr3d-export --int8 (7-bit weights by default) or serve the fp32 model"
    )
