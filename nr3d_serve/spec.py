"""The policy spec: what a policy consumes and produces, shared by every room of the project.

The torch policy, the ONNX file's ``nr3d.spec`` metadata, the service's ``GET /v1/policy`` and the clients all
speak this one structure. It is plain data (JSON-able); numpy only.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from nr3d_serve.errors import ConfigError, InputError

ActionKind = Literal["continuous", "quaternion", "binary"]
ACTION_KINDS: tuple[str, ...] = ("continuous", "quaternion", "binary")
SPEC_FORMAT_VERSION = 1

# The Koch-style arm's joints, named as LeRobot names them (docs/sim.md); actions and state add ``.pos``.
KOCH_JOINTS: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow_flex",
    "wrist_flex",
    "wrist_roll",
    "gripper",
)


# the other part names of a multipart POST /v1/act: a camera with one of them could not be sent
RESERVED_CAMERA_NAMES = ("state", "intrinsics", "seq")


@dataclass(frozen=True)
class CameraSpec:
    """One camera the policy reads: its name and the image size the model expects (pixels)."""

    name: str
    height: int
    width: int


@dataclass(frozen=True)
class PolicySpec:
    """Inputs and outputs of a policy.

    ``action_kinds[i]`` is the kind of action dimension ``i``; quaternion dimensions come in runs of four.
    ``intrinsics_required`` is False for policies trained in implicit-intrinsics mode (the service then ignores
    any intrinsics sent). ``extra`` carries everything else (model config, weights hash, parity figures).
    """

    cameras: tuple[CameraSpec, ...]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_kinds: tuple[str, ...]
    chunk_size: int
    fps: float
    head: Literal["act", "diffusion"] = "act"
    intrinsics_required: bool = True
    model_id: str = "nr3d"
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ConfigError("policy spec: at least one camera is required")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"policy spec: camera names must be unique, got {names}")
        for c in self.cameras:
            if not c.name or not isinstance(c.height, int) or not isinstance(c.width, int):
                raise ConfigError(f"policy spec: bad camera entry {c!r}")
            if c.name in RESERVED_CAMERA_NAMES:
                raise ConfigError(
                    f"policy spec: camera name {c.name!r} is reserved: POST /v1/act takes one multipart part per"
                    f" camera beside parts named {list(RESERVED_CAMERA_NAMES)}; rename the camera (its dataset"
                    " feature observation.images.<name>)"
                )
            if c.height <= 0 or c.width <= 0:
                raise ConfigError(
                    f"policy spec: camera {c.name!r} has non-positive size {c.height}x{c.width}"
                )
        if len(self.action_names) != len(self.action_kinds) or not self.action_names:
            raise ConfigError(
                f"policy spec: {len(self.action_names)} action names but {len(self.action_kinds)} action kinds;"
                " expected one kind per action dimension"
            )
        bad = [k for k in self.action_kinds if k not in ACTION_KINDS]
        if bad:
            raise ConfigError(f"policy spec: unknown action kinds {bad}; expected one of {ACTION_KINDS}")
        if self.chunk_size <= 0:
            raise ConfigError(f"policy spec: chunk_size must be positive, got {self.chunk_size}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"policy spec: fps must be finite and positive, got {self.fps}")
        if self.head not in ("act", "diffusion"):
            raise ConfigError(f"policy spec: head must be 'act' or 'diffusion', got {self.head!r}")

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["format_version"] = SPEC_FORMAT_VERSION
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicySpec:
        try:
            version = int(d.get("format_version", SPEC_FORMAT_VERSION))
            if version > SPEC_FORMAT_VERSION:
                raise ConfigError(
                    f"policy spec format_version {version} is newer than this nr3d understands"
                    f" ({SPEC_FORMAT_VERSION}); upgrade nr3d"
                )
            return cls(
                cameras=tuple(
                    CameraSpec(str(c["name"]), int(c["height"]), int(c["width"])) for c in d["cameras"]
                ),
                state_names=tuple(str(s) for s in d["state_names"]),
                action_names=tuple(str(s) for s in d["action_names"]),
                action_kinds=tuple(str(s) for s in d["action_kinds"]),
                chunk_size=int(d["chunk_size"]),
                fps=float(d["fps"]),
                head=d.get("head", "act"),
                intrinsics_required=bool(d.get("intrinsics_required", True)),
                model_id=str(d.get("model_id", "nr3d")),
                extra=dict(d.get("extra", {})),
            )
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"policy spec is malformed: {type(e).__name__}: {e}") from e

    @classmethod
    def from_json(cls, text: str) -> PolicySpec:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"policy spec is not valid JSON: {e}") from e
        if not isinstance(d, dict):
            raise ConfigError("policy spec must be a JSON object")
        return cls.from_dict(d)


def intrinsics_from_fov(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Pinhole matrix for a camera of vertical field of view ``fovy_deg`` with a centred principal point.

    Square pixels: fx = fy = H / (2 tan(fovy / 2)); cx = W / 2, cy = H / 2 (pixel-centre convention: pixel
    ``u`` spans [u, u+1), so the image centre is at W/2).
    """
    if not (0.0 < fovy_deg < 180.0):
        raise ConfigError(f"field of view must be in (0, 180) degrees, got {fovy_deg}")
    f = height / (2.0 * math.tan(math.radians(fovy_deg) / 2.0))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def check_intrinsics(k: np.ndarray, what: str) -> None:
    """InputError unless ``k`` (3x3) is finite in float32, has positive focal lengths and the last row [0, 0, 1]."""
    with np.errstate(over="ignore"):
        finite32 = np.all(np.isfinite(np.asarray(k, dtype=np.float64).astype(np.float32)))
    if not finite32:
        raise InputError(
            f"{what} contain NaN or infinite values, or numbers beyond float32's range: {np.asarray(k).tolist()}"
        )
    fx, fy = float(k[0, 0]), float(k[1, 1])
    if not (fx > 0 and fy > 0):
        raise InputError(f"{what}: focal lengths must be positive, got fx={fx}, fy={fy}")
    if (
        not math.isclose(float(k[2, 2]), 1.0, abs_tol=1e-6)
        or abs(float(k[2, 0])) + abs(float(k[2, 1])) > 1e-6
    ):
        raise InputError(f"{what}: last row must be [0, 0, 1], got {np.asarray(k)[2].tolist()}")


def scale_intrinsics(k: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by ``sx`` in width and ``sy`` in height (fx, cx scale with width)."""
    out = np.array(k, dtype=np.float32, copy=True)
    out[..., 0, 0] *= sx
    out[..., 0, 2] *= sx
    out[..., 1, 1] *= sy
    out[..., 1, 2] *= sy
    return out


def crop_intrinsics(k: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """Intrinsics after cropping an image whose new origin is pixel (x0, y0) of the old one."""
    out = np.array(k, dtype=np.float32, copy=True)
    out[..., 0, 2] -= x0
    out[..., 1, 2] -= y0
    return out


@dataclass
class Observation:
    """What a robot sends: one RGB uint8 (H, W, 3) image per camera, state in robot units, optional intrinsics."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    intrinsics: dict[str, np.ndarray] | None = None
    seq: int = 0
    stamp_ns: int = 0


@dataclass
class ActionChunk:
    """What a policy answers: ``actions`` (chunk, action_dim) float32 in robot units."""

    actions: np.ndarray
    names: tuple[str, ...]
    seq: int = 0
    frame_stamp_ns: int = 0
    model_id: str = ""
    timing_ms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """The one narrow interface: the torch policy, the ONNX runtime and the remote clients all implement it."""

    spec: PolicySpec

    def infer(self, obs: Observation) -> ActionChunk: ...

    def reset(self) -> None: ...
