"""Workspace manifest: what a user uploads beside the video (robot, capture joints, deployment
cameras, objects, randomisation region, instruction, declared human time, generation
parameters). Poses are in the robot base frame, meters, quaternions wxyz."""

from __future__ import annotations

import math
import re
from collections.abc import Collection
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from services.core.errors import ManifestError

# Arm joint counts of the built-in robots; a user-registered robot is checked by its own model.
KNOWN_ROBOT_ARM_JOINTS = {"xarm7": 7, "panda": 7}

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]


@dataclass(frozen=True)
class FrameSamplingParams:
    """How `ingest` picks frames from the capture video.

    frame_count: frames kept at most, one per uniform time window.
    blur_ratio: a window's sharpest frame is rejected as blurry when its variance of the
        Laplacian is below `blur_ratio` x the median over all windows.
    max_side: frames larger than this (pixels, longest side) are downscaled.
    """

    frame_count: int = 48
    blur_ratio: float = 0.3
    max_side: int = 1600

    def __post_init__(self) -> None:
        if not 2 <= self.frame_count <= 2000:
            raise ValueError("frame_count must be between 2 and 2000")
        if not 0.0 <= self.blur_ratio < 1.0:
            raise ValueError("blur_ratio must be in [0, 1)")
        if not 64 <= self.max_side <= 8192:
            raise ValueError("max_side must be between 64 and 8192")


class _Model(BaseModel):
    # NaN and Infinity are refused everywhere (a 422 with the path), never stored: Postgres
    # JSON refuses them, and a NaN passes every `abs(x - y) > tol` check.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Pose(_Model):
    """A rigid transform: position in meters, orientation as a unit quaternion (w, x, y, z)."""

    position: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @field_validator("orientation_wxyz")
    @classmethod
    def _unit_quaternion(cls, q: tuple[float, float, float, float]):
        norm = math.sqrt(sum(c * c for c in q))
        if not abs(norm - 1.0) <= 1e-3:  # written so that a NaN norm fails too
            raise ValueError(f"quaternion must have unit norm (got {norm:.4f})")
        return q


class Intrinsics(_Model):
    """Pinhole intrinsics in pixels, with optional OpenCV distortion (k1, k2, p1, p2[, k3])."""

    width: Annotated[int, Field(gt=0, le=16384)]
    height: Annotated[int, Field(gt=0, le=16384)]
    fx: PositiveFloat
    fy: PositiveFloat
    cx: float
    cy: float
    distortion: list[float] = Field(default_factory=list, max_length=8)


class FixedCamera(_Model):
    intrinsics: Intrinsics
    extrinsics: Pose = Field(description="camera pose in the robot base frame (OpenCV axes)")


class WristCamera(_Model):
    intrinsics: Intrinsics
    hand_eye: Pose = Field(description="camera pose in the end-effector (flange) frame")


class CaptureCamera(_Model):
    intrinsics: Intrinsics = Field(
        description="the hand-held video camera, for the video's resolution; SfM keeps them "
        "fixed (1-2 mm alignment instead of about 5 mm when it has to estimate them)"
    )


class Cameras(_Model):
    fixed: FixedCamera
    wrist: WristCamera | None = None
    capture: CaptureCamera | None = None


class Robot(_Model):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
    capture_joint_positions: Annotated[list[float], Field(min_length=1, max_length=32)] = Field(
        description="arm joint angles (radians) while the video was filmed"
    )
    base_pose: Pose = Pose(position=(0.0, 0.0, 0.0))

    @model_validator(mode="after")
    def _joint_count(self):
        expected = KNOWN_ROBOT_ARM_JOINTS.get(self.name)
        got = len(self.capture_joint_positions)
        if expected is not None and got != expected:
            raise ValueError(f"{self.name} has {expected} arm joints, got {got} joint positions")
        return self


# Mesh files the asset library reads from disk (services.assets.library.MESH_SUFFIXES) and
# other common mesh formats: such a name is a path, never a library asset.
_MESH_FILE_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".dae", ".off")


# An object the user uploads with the job (part `object_mesh.<name>` or `object_video.<name>`).
UPLOAD_ASSET_PATTERN = r"^upload:[A-Za-z0-9_-]{1,64}$"


def _looks_like_path(asset: str) -> bool:
    """Whether an objects[].asset names a file (a separator or a mesh suffix) rather than a
    library asset."""
    return "/" in asset or "\\" in asset or asset.lower().endswith(_MESH_FILE_SUFFIXES)


class ObjectSpec(_Model):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]
    asset: Annotated[str, Field(min_length=1, max_length=256)]
    size_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(
        description="axis-aligned extent in the object frame, meters"
    )
    initial_pose: Pose
    movable: bool = True

    @field_validator("asset")
    @classmethod
    def _library_asset(cls, asset: str, info: ValidationInfo):
        # Through the API only library names: a mesh path would be read on the worker.
        library = (info.context or {}).get("library_assets")
        if library is None or asset in library or re.match(UPLOAD_ASSET_PATTERN, asset):
            return asset
        known = ", ".join(sorted(library)) or "none"
        if _looks_like_path(asset):
            raise ValueError(
                f"asset {asset!r} is a file path; only library assets are accepted here "
                f"(known: {known})"
            )
        raise ValueError(f"unknown asset {asset!r}; known: {known}")


class Region(_Model):
    """Axis-aligned box in the robot base frame (meters) plus a yaw range (radians)."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (-math.pi, math.pi)

    @model_validator(mode="after")
    def _ordered(self):
        for axis in ("x", "y", "yaw"):
            lo, hi = getattr(self, axis)
            if lo > hi:
                raise ValueError(f"{axis} range is reversed ({lo} > {hi})")
        return self


class Randomisation(_Model):
    region: Region
    per_object: dict[str, Region] = Field(default_factory=dict)


class HumanTime(_Model):
    """Declared human time in seconds. capture_s defaults to the video length."""

    capture_s: NonNegativeFloat | None = None
    calibration_s: NonNegativeFloat = 0.0
    task_specification_s: NonNegativeFloat = 0.0


StageName = Literal[
    "ingest",
    "reconstruct",
    "align",
    "taskspec",
    "decompose",
    "tamp",
    "augment",
    "render",
    "assemble",
    "publish",
]


# A floor on trials per augment shard, so the elastic stage's shard count stays bounded
# (at most 4 x target_demos / floor shards for its whole trial budget).
MIN_AUGMENT_TRIALS_PER_SHARD = 20


class Generation(_Model):
    source_demos: Annotated[int, Field(ge=1, le=10_000)] = 50
    target_demos: Annotated[int, Field(ge=1, le=1_000_000)] = 1000
    width: Annotated[int, Field(ge=16, le=4096)] = 640
    height: Annotated[int, Field(ge=16, le=4096)] = 480
    fps: Annotated[int, Field(ge=1, le=240)] = 20
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    augment_trials_per_shard: Annotated[int, Field(ge=1, le=100_000)] = Field(
        default=100,
        description="augmentation trials per augment shard (trial i always gets the same seed); "
        f"at least {MIN_AUGMENT_TRIALS_PER_SHARD}, or half of target_demos when that is less",
    )
    action_space: Literal["joint", "ee"] = Field(
        default="joint",
        description="dataset actions: next joint target + gripper, or next TCP pose + gripper",
    )
    video_codec: Literal["h264", "hevc", "libsvtav1"] = Field(
        default="h264",
        description="dataset video codec (libsvtav1 is LeRobot's default; h264 encoded "
        "faster and smaller on rendered frames here)",
    )
    splat_preset: Literal["smoke", "demo", "default", "quality"] = Field(
        default="default",
        description="Gaussian-splat training budget (smoke: tests and quick looks; demo: "
        "minutes on a laptop CPU)",
    )
    environment_state: bool = Field(
        default=True,
        description="write the objects' poses per frame as observation.environment_state",
    )
    replay_check_episodes: Annotated[int, Field(ge=0, le=1000)] = Field(
        default=5,
        description="episodes the assemble stage replays closed loop in the twin (0: no check)",
    )
    ingest: FrameSamplingParams = FrameSamplingParams()
    until: StageName | None = Field(
        default=None, description="stop after this stage (the job then holds only its ancestors)"
    )

    @field_validator("augment_trials_per_shard")
    @classmethod
    def _trials_floor(cls, value: int, info):
        # Few trials per shard on a big target is a cost bomb: millions of tiny shards.
        target = info.data.get("target_demos")
        floor = min(MIN_AUGMENT_TRIALS_PER_SHARD, math.ceil(target / 2)) if target else 1
        if value < floor:
            raise ValueError(
                f"augment_trials_per_shard {value} is below the floor {floor} "
                f"(min({MIN_AUGMENT_TRIALS_PER_SHARD}, target_demos / 2))"
            )
        return value


class WorkspaceManifest(_Model):
    """Everything about one workspace capture except the video itself."""

    version: Literal["1"] = "1"
    robot: Robot
    cameras: Cameras
    objects: list[ObjectSpec] = Field(default_factory=list, max_length=64)
    randomisation: Randomisation | None = None
    instruction: Annotated[str, Field(min_length=1, max_length=1000)]
    human_time: HumanTime = HumanTime()
    generation: Generation = Generation()
    labels: list[Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}$")]] = Field(
        default_factory=list,
        max_length=32,
        description="labels of the job; a fine-tune selector {'labels': [...]} matches them",
    )

    @model_validator(mode="after")
    def _cross_checks(self):
        names = [o.name for o in self.objects]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"object names must be unique, repeated: {', '.join(duplicates)}")
        if self.randomisation is not None:
            unknown = sorted(set(self.randomisation.per_object) - set(names))
            if unknown:
                raise ValueError(f"randomisation names unknown objects: {', '.join(unknown)}")
        if not self.instruction.strip():
            raise ValueError("instruction is blank")
        return self


def parse_manifest(
    data: str | bytes | dict[str, Any], *, library_assets: Collection[str] | None = None
) -> WorkspaceManifest:
    """Validate a manifest from JSON text or a dict; raises ManifestError with one
    {path, message} per problem (path like "cameras.fixed.intrinsics.fx").

    library_assets: when given (the API), every objects[i].asset must be one of these names;
    file paths are refused. None (the embedded CLI): library names or mesh file paths."""
    context = None if library_assets is None else {"library_assets": frozenset(library_assets)}
    try:
        if isinstance(data, (str, bytes)):
            return WorkspaceManifest.model_validate_json(data, context=context)
        return WorkspaceManifest.model_validate(data, context=context)
    except ValidationError as exc:
        errors = [
            {"path": ".".join(str(p) for p in err["loc"]) or "$", "message": err["msg"]}
            for err in exc.errors(include_url=False)
        ]
        summary = "; ".join(f"{e['path']}: {e['message']}" for e in errors[:5])
        raise ManifestError(f"manifest is invalid: {summary}", errors=errors) from None


def manifest_json_schema() -> dict[str, Any]:
    """The published JSON Schema of the manifest (served at /v1/schemas/manifest)."""
    return WorkspaceManifest.model_json_schema()
