"""docker/: what can be checked without a Docker engine (none runs on CI's machine).

Every file the images COPY exists, and every file pyproject.toml names for the build is among them; every
command they run parses with the project's own parsers or imports; the serving images' install pulls no torch,
followed through the package's dependencies and extras; the health check polls a route the service really has;
every NR3D_* variable they set is a valid setting; and the compose file wires the arm to start only once the
service is ready.
"""

from __future__ import annotations

import shlex
from importlib.metadata import entry_points
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
DOCKERFILES = sorted(DOCKER.glob("*.Dockerfile"))


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    buf = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def exec_form(args: str) -> list[str]:
    """A CMD/ENTRYPOINT in JSON (exec) form -> argv."""
    import json

    argv = json.loads(args)
    assert isinstance(argv, list) and all(isinstance(a, str) for a in argv), args
    return argv


def env_of(path: Path) -> dict[str, str]:
    env: dict[str, str] = {}
    for word, rest in instructions(path):
        if word == "ENV":
            for item in shlex.split(rest):
                k, _, v = item.partition("=")
                env[k] = v
    return env


def scripts() -> set[str]:
    """The console scripts the installed distribution declares."""
    return {e.name for e in entry_points(group="console_scripts") if e.value.startswith("nr3d_")}


def test_there_are_the_three_images_and_the_compose_file() -> None:
    names = {p.name for p in DOCKERFILES}
    assert {"serve-cpu.Dockerfile", "serve-gpu.Dockerfile", "sim.Dockerfile"} <= names
    assert (DOCKER / "compose.yaml").is_file()


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_every_copied_path_exists_in_the_build_context(dockerfile: Path) -> None:
    copies = [rest for word, rest in instructions(dockerfile) if word == "COPY" and "--from" not in rest]
    assert copies
    for rest in copies:
        *sources, _dest = shlex.split(rest)
        for src in sources:
            assert (REPO / src).exists(), f"{dockerfile.name}: COPY {src} — no such path in the repository"


def pyproject() -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    return tomllib.loads((REPO / "pyproject.toml").read_text())


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_images_that_build_the_package_copy_every_file_pyproject_names(dockerfile: Path) -> None:
    # the build reads the readme and the license files: without LICENSE the image's wheel ships no license
    # (setuptools only warns, for now, that the pattern matched nothing)
    copied: set[str] = set()
    for word, rest in instructions(dockerfile):
        if word == "COPY" and "--from" not in rest:
            *sources, _dest = shlex.split(rest)
            copied.update(sources)
    if "pyproject.toml" not in copied:
        return
    project = pyproject()["project"]
    needed = [project["readme"], *project.get("license-files", [])]
    for path in needed:
        assert (REPO / path).is_file(), path
        assert path in copied, (
            f"{dockerfile.name}: pyproject.toml names {path}, which the image does not COPY"
        )


@pytest.mark.parametrize("name", ["serve-cpu.Dockerfile", "serve-gpu.Dockerfile"])
def test_serving_images_run_the_app_and_check_readiness(name: str, monkeypatch) -> None:
    path = DOCKER / name
    ins = instructions(path)
    cmd = exec_form(next(rest for word, rest in ins if word == "CMD"))
    assert cmd[:2] == ["uvicorn", "nr3d_serve.app:app"]
    import importlib

    module, _, attr = cmd[1].partition(":")
    assert hasattr(importlib.import_module(module), attr)
    # the health check must poll a route the service has, and the one that means "ready to serve"
    check = next(rest for word, rest in ins if word == "HEALTHCHECK")
    assert (
        "http://127.0.0.1:8000/readyz" in check and "--port" in cmd and cmd[cmd.index("--port") + 1] == "8000"
    )
    from nr3d_serve.app import create_app

    assert "/readyz" in create_app().openapi()["paths"]
    # every NR3D_* variable the image sets is a valid setting
    from nr3d_serve.settings import load_settings

    for k, v in env_of(path).items():
        if k.startswith("NR3D_"):
            monkeypatch.setenv(k, v)
    s = load_settings()
    assert s.zenoh_listen == ["tcp/0.0.0.0:7447"]
    if name == "serve-gpu.Dockerfile":
        assert s.providers[0] == "CUDAExecutionProvider"


def test_no_torch_in_the_serving_images() -> None:
    for name in ("serve-cpu.Dockerfile", "serve-gpu.Dockerfile"):
        runs = " ".join(rest for word, rest in instructions(DOCKER / name) if word == "RUN")
        assert "torch" not in runs and "[train]" not in runs and "[dev]" not in runs, name


def requirements_of(extras: set[str]) -> set[str]:
    """Names of the distributions `pip install '.[extras]'` asks for, following nr3d[...] self-references."""
    import re

    project = pyproject()["project"]
    optional = project.get("optional-dependencies", {})
    names: set[str] = set()
    todo, seen = [*project["dependencies"]], set()
    todo += [r for e in extras for r in optional[e]]
    while todo:
        req = todo.pop()
        m = re.match(r"\s*([A-Za-z0-9_.\-]+)\s*(?:\[([^\]]*)\])?", req)
        assert m, req
        name = m.group(1).lower().replace("_", "-")
        if name == project["name"]:
            for e in (m.group(2) or "").split(","):
                e = e.strip()
                if e and e not in seen:
                    seen.add(e)
                    todo += optional[e]
        else:
            names.add(name)
    return names


@pytest.mark.parametrize("name", ["serve-cpu.Dockerfile", "serve-gpu.Dockerfile"])
def test_serving_images_install_no_torch_through_the_package(name: str) -> None:
    # the package goes in as `.` (pip install / pip wheel) or as the wheel built from it: its dependencies and
    # the extras named, followed through nr3d[...], must hold no torch
    import re

    runs = " ".join(rest for word, rest in instructions(DOCKER / name) if word == "RUN")
    targets = re.findall(r"(?<![\w/])\.(?:\[([^\]]*)\])?(?=[\s'\"]|$)", runs)
    assert targets, f"{name}: no `pip install .` / `pip wheel .` found"
    extras = {e.strip() for t in targets for e in t.split(",") if e.strip()}
    pulled = requirements_of(extras)
    assert not {n for n in pulled if n.startswith("torch")}, (name, sorted(pulled))
    assert "onnxruntime" in pulled


def test_sim_image_runs_a_real_nr3d_sim_command() -> None:
    from nr3d_clients.sim.cli import build_parser

    ins = instructions(DOCKER / "sim.Dockerfile")
    entry = exec_form(next(rest for word, rest in ins if word == "ENTRYPOINT"))
    assert entry == ["nr3d-sim"] and "nr3d-sim" in scripts()
    cmd = exec_form(next(rest for word, rest in ins if word == "CMD"))
    args = build_parser().parse_args(cmd)
    assert args.command == "eval" and args.zenoh == "tcp/zenoh:7447"


def test_compose_wires_router_service_and_arm(monkeypatch) -> None:
    from nr3d_clients.sim.cli import build_parser

    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    svc = compose["services"]
    assert svc["zenoh"]["image"].startswith("eclipse/zenoh:")
    assert "--no-multicast-scouting" in svc["zenoh"]["command"]
    for name in ("serve", "arm"):
        build = svc[name]["build"]
        context = (DOCKER / build["context"]).resolve()
        assert context == REPO and (context / build["dockerfile"]).is_file(), name
    # the service reaches the router by its compose name, and its settings are valid
    from nr3d_serve.settings import load_settings

    for k, v in svc["serve"]["environment"].items():
        monkeypatch.setenv(k, str(v))
    s = load_settings()
    assert s.zenoh_mode == "client" and s.zenoh_connect == ["tcp/zenoh:7447"] and s.zenoh_listen == []
    # the arm waits for a healthy (= ready) service, and its command is a valid nr3d-sim eval
    assert svc["arm"]["depends_on"]["serve"]["condition"] == "service_healthy"
    args = build_parser().parse_args(svc["arm"]["command"])
    assert args.command == "eval" and args.zenoh == "tcp/zenoh:7447"
