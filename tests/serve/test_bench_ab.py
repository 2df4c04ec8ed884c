"""bench/serve_ab.py: the paired A/B runs two real services and compares them; bad variants are refused."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from serve_helpers import run_bench


def run_ab(*args: str) -> subprocess.CompletedProcess[str]:
    return run_bench("serve_ab.py", *args)


def test_ab_compares_two_running_services(models: dict[str, Path]) -> None:
    r = run_ab(
        "--model",
        str(models["act"]),
        "--b",
        "arg:--no-access-log env:NR3D_MAX_BATCH=1",
        "--blocks",
        "2",
        "--per-block",
        "5",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)  # one JSON object, nothing else on stdout
    assert out["b"] == "arg:--no-access-log env:NR3D_MAX_BATCH=1" and out["blocks"] == 2
    for key in ("a_zenoh", "a_http", "b_zenoh", "b_http"):
        assert out[f"{key}_overhead_ms_p50"] > 0
    assert out["zenoh_overhead_ratio_b_over_a"] > 0 and out["http_overhead_ratio_b_over_a"] > 0


def test_ab_refuses_a_variant_it_cannot_read(models: dict[str, Path], tmp_path: Path) -> None:
    for bad, says in (
        ("no-colon", "expected arg:"),
        ("env:NOEQUALS", "env needs NAME=value"),
        (f"tree:{tmp_path}", "has no nr3d_serve/app.py"),
        ("flag:--x", "unknown kind 'flag'"),
    ):
        r = run_ab("--model", str(models["act"]), "--b", bad)
        assert r.returncode != 0 and says in r.stderr, (bad, r.stderr[-500:])


def test_a_tree_variant_runs_that_tree_s_code(models: dict[str, Path], tmp_path: Path) -> None:
    """Run from the checkout, a ``tree:`` service must import the tree's nr3d_serve, not the checkout's (uvicorn
    puts its --app-dir, the current directory by default, ahead of PYTHONPATH): a tree whose app cannot even be
    imported must fail to start."""
    import shutil

    tree = tmp_path / "broken"
    shutil.copytree(Path(__file__).resolve().parents[2] / "nr3d_serve", tree / "nr3d_serve")
    app = tree / "nr3d_serve" / "app.py"
    app.write_text("this tree is broken on purpose\n" + app.read_text())
    r = run_ab("--model", str(models["act"]), "--a", f"tree:{tree}", "--blocks", "1", "--per-block", "5")
    assert r.returncode != 0, "service A started from the checkout's code, not the tree's"
    assert "broken on purpose" in r.stderr, r.stderr[-1000:]  # it failed on the tree's app, not elsewhere
