"""The service's settings: one pydantic-settings class read from ``NR3D_*`` environment variables.

Read once at start-up (``load_settings()``); tests build ``Settings(...)`` directly. Every bad value stops the
service with a :class:`ConfigError` naming the variable, the value given and what was expected.
"""

from __future__ import annotations

import difflib
import logging
import os
import re
import socket
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from nr3d_serve.errors import ConfigError
from nr3d_serve.zenoh_config import split_endpoints

log = logging.getLogger(__name__)

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.onnx"
ROBOT_ID_RE = re.compile(r"[A-Za-z0-9_\-.]+")  # always fullmatch: re.match with "$" lets "arm1\n" through

CsvList = Annotated[list[str], NoDecode]


def _split_csv(v: Any) -> Any:
    """``"a, b"`` -> ``["a", "b"]``; lists pass through (tests and code give lists)."""
    if isinstance(v, str):
        return [p.strip() for p in v.split(",") if p.strip()]
    return v


def _default_instance() -> str:
    raw = f"{socket.gethostname()}-{os.getpid()}"
    return re.sub(r"[^A-Za-z0-9_\-.]", "_", raw)


class Settings(BaseSettings):
    """Everything an operator can set. Environment variable = ``NR3D_`` + the field name in capitals."""

    model_config = SettingsConfigDict(env_prefix="NR3D_", extra="forbid", frozen=True)

    # --- the policy
    model: Path | None = Field(
        None, description="ONNX policy file; unset -> the bundled nr3d_serve/models/default.onnx"
    )
    threads: int = Field(
        0, ge=0, le=256, description="onnxruntime intra-op threads (0 = onnxruntime's choice)"
    )
    seed: int = Field(0, ge=0, description="seed of the generator that draws diffusion noise x_T")
    providers: CsvList = Field(
        default_factory=lambda: ["CPUExecutionProvider"],
        description="onnxruntime execution providers in order of preference, comma-separated"
        " (e.g. CUDAExecutionProvider,CPUExecutionProvider in the GPU image)",
    )

    # --- micro-batching (runtime.Batcher)
    max_batch: int = Field(8, ge=1, le=256, description="most requests fused into one onnxruntime run")
    batch_window_ms: float = Field(
        1.0,
        ge=0.0,
        le=100.0,
        description="when requests are already waiting, wait at most this long for more (a lone request never waits)",
    )
    concurrent_runs: int = Field(
        1,
        ge=1,
        le=64,
        description="onnxruntime runs in progress at once; more than 1 lets a small graph on NR3D_THREADS=1 use"
        " several cores for several robots (batching starts once every run slot is busy)",
    )

    malloc_tuning: bool = Field(
        True,
        description="fix glibc's malloc mmap/trim thresholds (8 MiB / 64 MiB) at start-up so per-request"
        " buffers are reused instead of page-faulted in again on every request (nr3d_serve/malloc.py)",
    )

    # --- input limits
    max_body_bytes: int = Field(16 << 20, ge=1024, description="largest HTTP body or Zenoh message accepted")
    max_image_pixels: int = Field(
        4096 * 4096, ge=1, description="largest image (width*height) accepted, checked before decoding"
    )
    jpeg_reduced_decode: bool = Field(
        True,
        description="decode a JPEG at 1/2, 1/4 or 1/8 scale (libjpeg's scaled IDCT) when that factor divides"
        " both its sides and leaves it at or above the model's input size, instead of decoding it whole and"
        " then shrinking it; its intrinsics are scaled with it",
    )
    max_frame_age_ms: float = Field(
        500.0, ge=0.0, description="frames older than this are dropped as stale (0 disables the check)"
    )

    # --- HTTP
    api_token: SecretStr | None = Field(
        None, description="when set, /v1/* requires 'Authorization: Bearer <token>'"
    )
    access_log_act: bool = Field(
        False,
        description="uvicorn's access log lines for answered POST /v1/act (refusals and every other route"
        " are always logged; at 30 Hz per robot these lines cost ~1 ms a request and say what the metrics say)",
    )

    # --- Zenoh
    zenoh_enabled: bool = True
    zenoh_mode: Literal["peer", "client", "router"] = "peer"
    zenoh_listen: CsvList = Field(
        default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447"
    )
    zenoh_connect: CsvList = Field(default_factory=list, description="endpoints to connect to")
    zenoh_config: Path | None = Field(
        None, description="a zenoh JSON5 config file (TLS, auth, access control)"
    )
    zenoh_multicast: bool = Field(
        False, description="multicast scouting (off: closed networks, explicit endpoints)"
    )
    robots: CsvList = Field(default_factory=lambda: ["*"], description="robot ids served, or '*' for all")
    instance: str = Field(
        default_factory=_default_instance, description="liveliness token nr3d/service/<instance>"
    )
    zenoh_workers: int = Field(16, ge=1, le=256, description="threads handling Zenoh frames and queries")

    _split = field_validator("zenoh_listen", "zenoh_connect", "robots", "providers", mode="before")(
        _split_csv
    )

    @field_validator("providers")
    @classmethod
    def _providers(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError(
                "at least one onnxruntime execution provider is required, e.g. CPUExecutionProvider"
            )
        for p in v:
            if not re.fullmatch(r"[A-Za-z]+ExecutionProvider", p):
                raise ValueError(
                    f"{p!r} is not an onnxruntime execution provider name (like CPUExecutionProvider)"
                )
        return v

    @field_validator("zenoh_listen", "zenoh_connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return split_endpoints(v)

    @field_validator("robots")
    @classmethod
    def _robots(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("at least one robot id (or '*') is required")
        if "*" in v:
            return ["*"]
        for r in v:
            if not ROBOT_ID_RE.fullmatch(r):
                raise ValueError(f"robot id {r!r} may only use letters, digits, '_', '-', '.'")
        twice = sorted({r for r in v if v.count(r) > 1})  # a handful of ids: quadratic is nothing here
        if twice:
            raise ValueError(f"robot id(s) {twice} listed more than once; each robot would be served twice")
        return v

    @field_validator("model", "zenoh_config", mode="before")
    @classmethod
    def _path_not_empty(cls, v: Any) -> Any:
        # an empty value (compose's ${MODEL} with MODEL unset) would otherwise be the path '.'
        if isinstance(v, str) and not v.strip():
            raise ValueError("is set but empty: give a file, or unset the variable (its default applies)")
        return v

    @field_validator("api_token")
    @classmethod
    def _token(cls, v: SecretStr | None) -> SecretStr | None:
        # an empty value (compose's ${TOKEN} with TOKEN unset) would otherwise accept an empty bearer token
        if v is not None and not v.get_secret_value().strip():
            raise ValueError("is set but empty: give a token, or unset the variable to serve without one")
        if v is not None and not re.fullmatch(r"[\x21-\x7e]+", v.get_secret_value()):
            # HTTP strips a header's surrounding whitespace and carries only ASCII reliably: no client could send
            # such a token, and every request would get 401
            raise ValueError(
                "may only hold visible ASCII characters, no spaces or line breaks (a secret file's trailing"
                " newline?); expected a bearer token such as the output of `openssl rand -hex 32`"
            )
        return v

    @field_validator("instance")
    @classmethod
    def _instance(cls, v: str) -> str:
        if not ROBOT_ID_RE.fullmatch(v):
            raise ValueError(f"instance {v!r} may only use letters, digits, '_', '-', '.'")
        return v

    @model_validator(mode="after")
    def _files(self) -> Settings:
        if self.zenoh_config is not None and not self.zenoh_config.is_file():
            raise ValueError(f"NR3D_ZENOH_CONFIG: no such file {str(self.zenoh_config)!r}")
        if self.model is not None and not self.model.is_file():
            raise ValueError(f"NR3D_MODEL: no such file {str(self.model)!r}")
        return self

    def model_path(self) -> Path:
        """The policy to load: ``NR3D_MODEL``, else the bundled default, else a ConfigError naming the variable."""
        if self.model is not None:
            return self.model
        if DEFAULT_MODEL.is_file():
            return DEFAULT_MODEL
        raise ConfigError(
            f"no policy to serve: set NR3D_MODEL to an exported .onnx file (the bundled default {DEFAULT_MODEL}"
            " is not installed)"
        )

    def token(self) -> str | None:
        return self.api_token.get_secret_value() if self.api_token is not None else None


def unknown_variables(environ: dict[str, str] | None = None) -> list[str]:
    """The ``NR3D_*`` variables set in ``environ`` (default: this process's) that no setting reads, each with
    the setting it most likely meant: pydantic-settings ignores them, so a typo would silently keep a default."""
    env = os.environ if environ is None else environ
    known = [f"NR3D_{name.upper()}" for name in Settings.model_fields]
    out = []
    for var in sorted(k for k in env if k.upper().startswith("NR3D_") and k.upper() not in known):
        close = difflib.get_close_matches(var.upper(), known, n=1)
        out.append(f"{var} (did you mean {close[0]}?)" if close else var)
    return out


def load_settings(**overrides: Any) -> Settings:
    """Settings from the environment (and ``overrides``), with pydantic's errors turned into one ConfigError;
    ``NR3D_*`` variables that no setting reads are logged as a warning, naming the likely one."""
    unknown = unknown_variables()
    if unknown:
        log.warning("ignoring NR3D_* variables no setting reads: %s", ", ".join(unknown))
    try:
        return Settings(**overrides)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            loc = ".".join(str(p) for p in err["loc"])
            var = f"NR3D_{loc.upper()}" if loc else "settings"
            got = "<hidden>" if loc == "api_token" else err.get("input")  # never log a secret
            lines.append(f"{var}: {err['msg']} (got {got!r})" if loc else f"{err['msg']}")
        raise ConfigError("invalid service settings:\n  " + "\n  ".join(lines)) from e
