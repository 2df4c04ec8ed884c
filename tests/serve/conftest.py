"""Service test fixtures: contract-conforming ONNX models (tests/serve/contract_model.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from contract_model import build_contract_model


@pytest.fixture(scope="session")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("contract_models")
    return {
        "act": build_contract_model(d / "act.onnx"),
        "diffusion": build_contract_model(d / "diffusion.onnx", head="diffusion"),
        "implicit": build_contract_model(d / "implicit.onnx", intrinsics_required=False, model_id="implicit"),
        # a few ms per run on one thread: concurrent requests really pile up behind it
        "trunk": build_contract_model(d / "trunk.onnx", trunk=True, height=64, width=64, model_id="trunk"),
    }
