"""Synthetic workspace captures: from a scene description or an upload manifest, film the
static workspace (textured room, table, clutter, the robot at its capture joints; movable
objects absent) along a seeded hand-held orbit with pybullet's TinyRenderer, and write what a
user would upload (capture.mp4, manifest.json, fixed/wrist camera stills) plus the ground
truth a test needs (per-frame intrinsics and camera poses in the robot base frame)."""

from __future__ import annotations

import itertools
import json
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.core.camera import Matrix4, look_at, matrix_to_pose, pose_to_matrix
from services.core.errors import InvalidInput, ManifestError
from services.core.manifest import (
    Cameras,
    CaptureCamera,
    FixedCamera,
    Intrinsics,
    ObjectSpec,
    Randomisation,
    Region,
    Robot,
    WorkspaceManifest,
    WristCamera,
    parse_manifest,
)
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription, Support
from services.robots import get_robot
from services.synthetic.orbit import HandHeldOrbit, phone_intrinsics
from services.synthetic.photometric import (
    ROLLING_SHUTTER_BANDS,
    Photometric,
    add_sensor_noise,
    jpeg_round_trip,
    white_balance_gains,
)

FPS = 30
# Table top height above the floor (meters); the world frame has the floor at z = 0.
TABLE_HEIGHT_M = 0.75
# Motion blur: sub-frames averaged per frame, spread over this share of the frame interval.
BLUR_SUBFRAMES = 4
BLUR_SHUTTER = 0.5
# Low light: the scene gets this share of the normal exposure before sensor noise.
LOW_LIGHT_GAIN = 0.32
GROUND_TRUTH_VERSION = 1


@dataclass(frozen=True)
class CaptureResult:
    """What synthesize_capture wrote and what it cost. Paths are inside out_dir; timings in
    seconds (renders counts every TinyRenderer call, motion-blur sub-frames included)."""

    out_dir: Path
    video: Path
    fixed_image: Path
    wrist_image: Path | None
    manifest: Path
    ground_truth: Path
    robot: str
    seed: int
    frames: int
    size: tuple[int, int]
    renders: int
    build_s: float
    render_s: float
    encode_s: float
    total_s: float

    @property
    def render_ms_per_image(self) -> float:
        return 1000.0 * self.render_s / max(self.renders, 1)

    def summary(self) -> dict[str, Any]:
        """The JSON-ready line the CLI prints."""
        return {
            "out_dir": str(self.out_dir),
            "video": self.video.name,
            "robot": self.robot,
            "seed": self.seed,
            "frames": self.frames,
            "size": list(self.size),
            "renders": self.renders,
            "render_ms_per_image": round(self.render_ms_per_image, 1),
            "build_s": round(self.build_s, 2),
            "render_s": round(self.render_s, 2),
            "encode_s": round(self.encode_s, 2),
            "total_s": round(self.total_s, 2),
        }


@dataclass(frozen=True)
class _CaptureSpec:
    """The parts of a scene or manifest a capture needs, in one shape (robot base frame)."""

    manifest: WorkspaceManifest
    support: Support


# --- inputs ------------------------------------------------------------------------------


def load_capture_input(source: str | Path | dict | WorkspaceManifest | SceneDescription):
    """A WorkspaceManifest or SceneDescription from an object, a dict, or a JSON file path.
    Raises InvalidInput (ManifestError for manifests) when it validates as neither."""
    if isinstance(source, WorkspaceManifest | SceneDescription):
        return source
    if isinstance(source, str | Path):
        path = Path(source)
        if not path.is_file():
            raise InvalidInput(
                f"no scene or manifest file at {path}",
                errors=[{"path": "scene", "message": "file not found"}],
            )
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise InvalidInput(
                f"{path} is not JSON: {exc}", errors=[{"path": "$", "message": str(exc)}]
            ) from None
    else:
        data = source
    if not isinstance(data, dict):
        raise InvalidInput("a scene or manifest must be a JSON object")
    looks_like_scene = "support" in data or any(
        isinstance(o, dict) and ("category" in o or "mass_kg" in o) for o in data.get("objects", [])
    )
    if looks_like_scene:
        try:
            return SceneDescription.model_validate(data)
        except ValueError as exc:
            raise InvalidInput(f"scene description is invalid: {exc}") from None
    try:
        return parse_manifest(data)
    except ManifestError as manifest_error:
        try:
            return SceneDescription.model_validate(data)
        except ValueError:
            raise manifest_error from None


def default_fixed_camera(
    *, target=(0.45, 0.0, 0.05), eye=(1.15, 0.0, 0.65), width: int = 640, height: int = 480
) -> FixedCamera:
    """A fixed camera in front of and above the workspace looking back at it (robot base
    frame, meters): the usual third-person view of tabletop datasets."""
    fx = 0.85 * width
    intr = Intrinsics(
        width=width, height=height, fx=fx, fy=fx, cx=(width - 1) / 2, cy=(height - 1) / 2
    )
    return FixedCamera(intrinsics=intr, extrinsics=matrix_to_pose(look_at(eye, target)))


def default_wrist_camera(*, width: int = 640, height: int = 480) -> WristCamera:
    """A wide-angle wrist camera 9 cm off the tool axis (along +x of the wrist-camera link)
    and 2 cm forward, looking along the tool (+z, as on the Panda hand and the xArm flange)
    tilted 12 degrees towards the axis; image-down points at the axis, so the fingers show
    at the bottom of the image."""
    tilt = math.radians(12.0)
    z_cam = np.array([-math.sin(tilt), 0.0, math.cos(tilt)])
    x_cam = np.array([0.0, 1.0, 0.0])
    hand_eye = np.eye(4)
    hand_eye[:3, :3] = np.stack([x_cam, np.cross(z_cam, x_cam), z_cam], axis=1)
    hand_eye[:3, 3] = (0.09, 0.0, 0.02)
    fx = 0.62 * width
    intr = Intrinsics(
        width=width, height=height, fx=fx, fy=fx, cx=(width - 1) / 2, cy=(height - 1) / 2
    )
    return WristCamera(intrinsics=intr, hand_eye=matrix_to_pose(hand_eye))


def _randomisation_from_scene(scene: SceneDescription) -> Randomisation:
    regions = {o.name: o.region for o in scene.objects if o.region is not None}
    if regions:
        xs = [v for r in regions.values() for v in r.x]
        ys = [v for r in regions.values() for v in r.y]
    else:
        xs = [o.initial_pose.position[0] for o in scene.objects] or [0.35, 0.6]
        ys = [o.initial_pose.position[1] for o in scene.objects] or [-0.25, 0.25]
    region = Region(x=(min(xs), max(xs)), y=(min(ys), max(ys)))
    return Randomisation(region=region, per_object=regions)


def _manifest_from_scene(scene: SceneDescription) -> WorkspaceManifest:
    return WorkspaceManifest(
        robot=Robot(
            name=scene.robot.name,
            capture_joint_positions=list(scene.robot.capture_joint_positions),
            base_pose=scene.robot.base_pose,
        ),
        cameras=scene.cameras,
        objects=[
            ObjectSpec(
                name=o.name,
                asset=o.asset,
                size_m=o.size_m,
                initial_pose=o.initial_pose,
                movable=o.movable,
            )
            for o in scene.objects
        ],
        randomisation=_randomisation_from_scene(scene),
        instruction=scene.instruction,
    )


def _capture_spec(loaded: WorkspaceManifest | SceneDescription, robot: RobotConfig) -> _CaptureSpec:
    """The manifest to film and upload, for `robot` (a different robot than the source names
    is filmed at its home joints with a default wrist camera for its flange)."""
    if isinstance(loaded, SceneDescription):
        manifest, support = _manifest_from_scene(loaded), loaded.support
    else:
        manifest, support = loaded, Support()
    if robot.name != manifest.robot.name:
        cameras = Cameras(fixed=manifest.cameras.fixed, wrist=default_wrist_camera())
        manifest = manifest.model_copy(
            update={
                "robot": Robot(name=robot.name, capture_joint_positions=list(robot.home)),
                "cameras": cameras,
            }
        )
        manifest = parse_manifest(manifest.model_dump(mode="json"))
    joints = manifest.robot.capture_joint_positions
    if len(joints) != len(robot.arm_joints):
        raise InvalidInput(
            f"{robot.name} has {len(robot.arm_joints)} arm joints, got {len(joints)} positions",
            errors=[{"path": "robot.capture_joint_positions", "message": "wrong joint count"}],
        )
    return _CaptureSpec(manifest=manifest, support=support)


def _resolve_robot(
    robot: str | RobotConfig | None, loaded: WorkspaceManifest | SceneDescription
) -> RobotConfig:
    if isinstance(robot, RobotConfig):
        return robot
    return get_robot(robot or loaded.robot.name)


# --- geometry of the session ------------------------------------------------------------


def _world_from_base(rng: np.random.Generator, support: Support) -> Matrix4:
    """A seeded robot base pose in the world (floor at z = 0, table top TABLE_HEIGHT_M above
    it): a yaw anywhere and an offset of up to 1.5 m, so alignment to the robot is not the
    identity."""
    yaw = rng.uniform(-math.pi, math.pi)
    out = np.eye(4)
    out[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    out[:3, 3] = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), TABLE_HEIGHT_M - support.top_z)
    return out


def _workspace_box(manifest: WorkspaceManifest) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x range, y range) in the base frame covering the randomisation regions and objects."""
    xs: list[float] = []
    ys: list[float] = []
    if manifest.randomisation is not None:
        for region in [manifest.randomisation.region, *manifest.randomisation.per_object.values()]:
            xs += list(region.x)
            ys += list(region.y)
    for obj in manifest.objects:
        x, y, _ = obj.initial_pose.position
        r = max(obj.size_m[:2]) / 2
        xs += [x - r, x + r]
        ys += [y - r, y + r]
    if not xs:
        xs, ys = [0.3, 0.6], [-0.2, 0.2]
    return (min(xs), max(xs)), (min(ys), max(ys))


def _orbit(
    rng: np.random.Generator, manifest: WorkspaceManifest, support: Support, duration_s: float
) -> HandHeldOrbit:
    (x_lo, x_hi), (y_lo, y_hi) = _workspace_box(manifest)
    centre = np.array([(x_lo + x_hi) / 2, (y_lo + y_hi) / 2, support.top_z + 0.05])
    # Aim between the objects' area and the arm so the robot stays in most frames.
    arm = np.array([0.0, 0.0, support.top_z + 0.4])
    aim = 0.65 * centre + 0.35 * arm
    return HandHeldOrbit.draw(rng, centre=centre, aim=aim, duration_s=duration_s)


# --- image formation --------------------------------------------------------------------


def _exposure_gains(
    rng: np.random.Generator, n: int, low_light: bool, scale: float = 1.0
) -> npt.NDArray[np.float64]:
    """Per-frame gain: a slow auto-exposure drift (about +-12 % times `scale`) with a few
    small steps."""
    t = np.arange(n) / FPS
    drift = np.zeros(n)
    for _ in range(3):
        drift += rng.uniform(0.02, 0.05) * np.sin(
            2 * math.pi * rng.uniform(0.1, 0.6) * t + rng.uniform(0, 6.3)
        )
    steps = np.zeros(n)
    for _ in range(2):
        at = int(rng.integers(0, n))
        steps[at:] += rng.uniform(-0.04, 0.04)
    gains = np.exp(drift + steps) if scale == 1.0 else np.exp(scale * (drift + steps))
    return gains * (LOW_LIGHT_GAIN if low_light else 1.0)


def _develop(
    linear: npt.NDArray[np.float64],
    gain: float,
    rng: np.random.Generator,
    low_light: bool,
    *,
    white_balance: npt.NDArray[np.float64] | None = None,
    sensor_noise: float = 0.0,
    noise_rng: np.random.Generator | None = None,
) -> npt.NDArray[np.uint8]:
    """Apply exposure gain, white balance (RGB gains) and, in low light, shot and read noise,
    then `sensor_noise` (levels, from `noise_rng`); quantise to 8 bits."""
    img = linear * gain
    if white_balance is not None:
        img = img * white_balance
    if low_light:
        shot = rng.standard_normal(img.shape) * np.sqrt(np.maximum(img, 0.0) * 0.6)
        read = rng.standard_normal(img.shape) * 2.0
        img = img + shot + read
    if sensor_noise > 0 and noise_rng is not None:
        img = add_sensor_noise(img, sensor_noise, noise_rng)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _x264_cpu_flags() -> str:
    """The instruction sets libx264 may use. Measured with libx264 in PyAV 18 on an AVX-512
    machine: its AVX-512 code made the bitstream of small frames (160x120) differ from run to
    run in one process, and AVX/AVX2 gave other bytes than plain C, while MMX2..SSE2 matched
    C exactly. Capping at SSE2 keeps the bytes a pure function of the frames on any x86-64
    machine for about 25 % more encoding time; elsewhere x264 runs its C code."""
    if platform.machine().lower() in {"x86_64", "amd64"}:
        return "MMX2,SSE,SSE2,SSE2Fast"
    return "0"


def _encode_video(
    path: Path,
    frames: Sequence[npt.NDArray[np.uint8]],
    fps: int,
    *,
    crf: int = 17,
    bitrate_kbps: int | None = None,
) -> None:
    """H.264 (libx264, yuv420p) in MP4 at constant quality `crf`, or at an average
    `bitrate_kbps` (a phone's rate control), with one encoder thread and a fixed instruction
    set so the bytes are the same on every machine for the same frames."""
    import av

    width, height = frames[0].shape[1], frames[0].shape[0]
    with av.open(str(path), "w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=Fraction(fps))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        options = {"preset": "medium", "crf": str(crf)}
        if bitrate_kbps is not None:
            del options["crf"]
            stream.bit_rate = bitrate_kbps * 1000
        stream.options = options | {"threads": "1", "x264-params": f"asm={_x264_cpu_flags()}"}
        for rgb in frames:
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def _intrinsics_dict(intr: Intrinsics) -> dict[str, float]:
    return {
        "fx": intr.fx,
        "fy": intr.fy,
        "cx": intr.cx,
        "cy": intr.cy,
        "width": intr.width,
        "height": intr.height,
    }


def _rounded(matrix: Matrix4) -> list[list[float]]:
    return [[round(float(v), 9) for v in row] for row in matrix]


# --- the capture ------------------------------------------------------------------------


@dataclass(frozen=True)
class CapturePlan:
    """Every seeded decision of one capture, before anything is rendered: the robot and the
    manifest to upload, the robot base pose in the world (4x4), the video camera's
    intrinsics, the hand-held orbit, per-frame exposure gains, and the seeds of the world's
    textures and layout (`world_seed`) and of the sensor noise (`noise_seed`); the
    photometric options with their per-frame white-balance gains ((N, 3) or None) and the
    seed of their noise (`photometric_seed`)."""

    robot: RobotConfig
    manifest: WorkspaceManifest
    support: Support
    seed: int
    frames: int
    size: tuple[int, int]
    textured_robot: bool
    low_light: bool
    motion_blur: bool
    world_from_base: Matrix4
    intrinsics: Intrinsics
    orbit: HandHeldOrbit
    gains: npt.NDArray[np.float64]
    world_seed: np.random.SeedSequence
    noise_seed: np.random.SeedSequence
    photometric: Photometric = field(default_factory=Photometric)
    white_balance: npt.NDArray[np.float64] | None = None
    photometric_seed: np.random.SeedSequence | None = None

    def frame_time(self, index: int) -> float:
        """Seconds since the start of the video of frame `index`."""
        return index / FPS

    def camera_pose(self, index: int) -> Matrix4:
        """Camera-to-robot-base pose (OpenCV axes) of frame `index` (mid-exposure)."""
        return self.orbit.pose_at(self.frame_time(index))

    def build_world(self):
        """The static world this capture films (a CaptureWorld; close() it when done)."""
        # pybullet: heavy, and only building the world needs it (not reading a capture)
        from services.synthetic.world import CaptureWorld, Lighting, StaticObject

        manifest = self.manifest
        options = self.photometric
        lighting = Lighting(
            specular=Lighting.specular if options.specular is None else options.specular,
            shadows=options.shadows,
        )
        return CaptureWorld.build(
            rng=np.random.default_rng(self.world_seed),
            world_from_base=self.world_from_base,
            robot=self.robot,
            joint_positions=manifest.robot.capture_joint_positions,
            robot_base_pose=pose_to_matrix(manifest.robot.base_pose),
            support=self.support,
            keep_clear=_workspace_box(manifest),
            static_objects=[
                StaticObject(o.name, o.asset, o.size_m, pose_to_matrix(o.initial_pose))
                for o in manifest.objects
                if not o.movable
            ],
            textured_robot=self.textured_robot,
            lighting=lighting,
            table_material=options.table_material,
            wall_material=options.wall_material,
        )


def plan_capture(
    scene_or_manifest: str | Path | dict | WorkspaceManifest | SceneDescription,
    *,
    seed: int,
    robot: str | RobotConfig | None = None,
    frames: int = 120,
    size: tuple[int, int] = (640, 480),
    textured_robot: bool = True,
    low_light: bool = False,
    motion_blur: bool = False,
    photometric: Photometric | None = None,
) -> CapturePlan:
    """Validate the arguments and draw every random choice of a capture from `seed` (see
    synthesize_capture). Raises InvalidInput on a bad input, frame count, size or seed."""
    width, height = size
    if not 2 <= frames <= 3000:
        raise InvalidInput(
            "frames must be between 2 and 3000",
            errors=[{"path": "frames", "message": "out of range"}],
        )
    if width % 2 or height % 2 or not (32 <= width <= 4096 and 32 <= height <= 4096):
        raise InvalidInput(
            f"size must be even and 32-4096 pixels per side, got {width}x{height}",
            errors=[{"path": "size", "message": "invalid size"}],
        )
    if not 0 <= seed < 2**63:
        raise InvalidInput(
            "seed must be a non-negative integer", errors=[{"path": "seed", "message": "invalid"}]
        )
    loaded = load_capture_input(scene_or_manifest)
    config = _resolve_robot(robot, loaded)
    spec = _capture_spec(loaded, config)
    # SeedSequence children do not depend on how many are spawned: the first six stay the
    # same as before the seventh (the photometric options') was added.
    place_seed, path_seed, camera_seed, exposure_seed, world_seed, noise_seed, photo_seed = (
        np.random.SeedSequence(seed).spawn(7)
    )
    photometric = photometric or Photometric()
    if photometric.seed is not None:
        photo_seed = np.random.SeedSequence(photometric.seed)
    wb_seed, photo_noise_seed = photo_seed.spawn(2)
    white_balance = (
        white_balance_gains(
            np.random.default_rng(wb_seed), frames, photometric.white_balance_drift, FPS
        )
        if photometric.white_balance_drift > 0
        else None
    )
    intrinsics = phone_intrinsics(np.random.default_rng(camera_seed), width, height)
    # The upload declares the phone's calibration, as a user who calibrated it would.
    cameras = spec.manifest.cameras.model_copy(
        update={"capture": CaptureCamera(intrinsics=intrinsics)}
    )
    return CapturePlan(
        robot=config,
        manifest=spec.manifest.model_copy(update={"cameras": cameras}),
        support=spec.support,
        seed=seed,
        frames=frames,
        size=(width, height),
        textured_robot=textured_robot,
        low_light=low_light,
        motion_blur=motion_blur,
        world_from_base=_world_from_base(np.random.default_rng(place_seed), spec.support),
        intrinsics=intrinsics,
        orbit=_orbit(np.random.default_rng(path_seed), spec.manifest, spec.support, frames / FPS),
        gains=_exposure_gains(
            np.random.default_rng(exposure_seed), frames, low_light, photometric.exposure_drift
        ),
        world_seed=world_seed,
        noise_seed=noise_seed,
        photometric=photometric,
        white_balance=white_balance,
        photometric_seed=photo_noise_seed,
    )


def synthesize_capture(
    scene_or_manifest: str | Path | dict | WorkspaceManifest | SceneDescription,
    out_dir: str | Path,
    *,
    seed: int,
    robot: str | RobotConfig | None = None,
    frames: int = 120,
    size: tuple[int, int] = (640, 480),
    textured_robot: bool = True,
    low_light: bool = False,
    motion_blur: bool = False,
    robot_in_video: bool = True,
    photometric: Photometric | None = None,
) -> CaptureResult:
    """Film the workspace of a scene description or manifest and write into out_dir:
    capture.mp4 (H.264, yuv420p, 30 fps, `size` = (width, height) pixels), fixed_camera.png
    and wrist_camera.png (the deployment cameras at the capture joints, from the manifest
    calibration; wrist pose = FK(wrist-camera link) x hand_eye), manifest.json (the upload,
    a valid WorkspaceManifest) and ground_truth.json (per-frame intrinsics and camera-to-
    robot-base poses, the robot base pose in the world, object poses).

    The robot stands at its capture joints, its base at a seeded pose in the world; movable
    objects are absent (listed with their initial poses in the manifest and ground truth).
    `robot` overrides the robot the input names (then filmed at its home joints).
    textured_robot=False keeps the robot's own plain visuals; low_light darkens the exposure
    and adds sensor noise; motion_blur averages sub-frames over half a frame interval;
    robot_in_video=False films the video without the robot (the stills still show it): a
    capture that missed the robot. `photometric` adds shadows, highlights, drift, noise,
    phone bitrates, JPEG stills, rolling shutter and other materials (see Photometric; the
    default films the classic look byte for byte, and ground_truth.json then records them).
    Deterministic for a seed: same ground truth, same video bytes. Renders use a private
    pybullet DIRECT client (TinyRenderer: about 0.15 s per 640x480 image, 0.1 s at 480x360)."""
    started = time.perf_counter()
    plan = plan_capture(
        scene_or_manifest,
        seed=seed,
        robot=robot,
        frames=frames,
        size=size,
        textured_robot=textured_robot,
        low_light=low_light,
        motion_blur=motion_blur,
        photometric=photometric,
    )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest = plan.manifest
    t0 = time.perf_counter()
    world = plan.build_world()
    build_s = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        if robot_in_video:
            images, renders = _film(plan, world)
        else:
            with world.robot_hidden():
                images, renders = _film(plan, world)
        fixed = manifest.cameras.fixed
        fixed_pose = pose_to_matrix(fixed.extrinsics)
        fixed_path = out / "fixed_camera.png"
        _save_still(fixed_path, world.render(fixed_pose, fixed.intrinsics)[0], plan)
        renders += 1
        wrist_path = None
        wrist_record = None
        wrist = manifest.cameras.wrist
        if wrist is not None and world.wrist_link_pose_base is not None:
            wrist_pose = world.wrist_link_pose_base @ pose_to_matrix(wrist.hand_eye)
            wrist_path = out / "wrist_camera.png"
            _save_still(wrist_path, world.render(wrist_pose, wrist.intrinsics)[0], plan)
            renders += 1
            wrist_record = {
                "intrinsics": _intrinsics_dict(wrist.intrinsics),
                "robot_base_from_camera": _rounded(wrist_pose),
                "robot_base_from_wrist_link": _rounded(world.wrist_link_pose_base),
                "wrist_link": plan.robot.wrist_camera_link,
            }
        render_s = time.perf_counter() - t0
        clutter = world.static_boxes_base
    finally:
        world.close()

    t0 = time.perf_counter()
    video = out / "capture.mp4"
    _encode_video(
        video,
        images,
        FPS,
        crf=plan.photometric.video_crf,
        bitrate_kbps=plan.photometric.video_bitrate_kbps,
    )
    encode_s = time.perf_counter() - t0

    manifest_path = out / "manifest.json"
    manifest_path.write_text(
        json.dumps(manifest.model_dump(mode="json"), indent=2) + "\n", encoding="utf-8"
    )
    truth = _ground_truth(plan, fixed_pose, wrist_record, clutter)
    truth_path = out / "ground_truth.json"
    truth_path.write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return CaptureResult(
        out_dir=out,
        video=video,
        fixed_image=fixed_path,
        wrist_image=wrist_path,
        manifest=manifest_path,
        ground_truth=truth_path,
        robot=plan.robot.name,
        seed=seed,
        frames=plan.frames,
        size=plan.size,
        renders=renders,
        build_s=build_s,
        render_s=render_s,
        encode_s=encode_s,
        total_s=time.perf_counter() - started,
    )


def _film(plan: CapturePlan, world) -> tuple[list[npt.NDArray[np.uint8]], int]:
    """The video frames (H, W, 3 uint8) and how many images were rendered for them."""
    width, height = plan.size
    noise_rng = np.random.default_rng(plan.noise_seed)
    options = plan.photometric
    photo_rng = np.random.default_rng(plan.photometric_seed)
    images = []
    renders = 0
    for i in range(plan.frames):
        t = plan.frame_time(i)
        if plan.motion_blur:
            spread = (np.arange(BLUR_SUBFRAMES) / (BLUR_SUBFRAMES - 1) - 0.5) * BLUR_SHUTTER / FPS
            linear = np.zeros((height, width, 3))
            for dt in spread:
                image, n = _render_exposure(plan, world, t + dt)
                linear += image
                renders += n
            linear /= BLUR_SUBFRAMES
        elif options.rolling_shutter_ms > 0:
            linear, n = _render_exposure(plan, world, t)
            linear = linear.astype(np.float64)
            renders += n
        else:
            linear = world.render(plan.camera_pose(i), plan.intrinsics)[0].astype(np.float64)
            renders += 1
        images.append(
            _develop(
                linear,
                float(plan.gains[i]),
                noise_rng,
                plan.low_light,
                white_balance=None if plan.white_balance is None else plan.white_balance[i],
                sensor_noise=options.sensor_noise,
                noise_rng=photo_rng,
            )
        )
    return images, renders


def _render_exposure(plan: CapturePlan, world, t: float) -> tuple[npt.NDArray[np.uint8], int]:
    """The image exposed around time t (seconds) and how many renders it took: one render
    with a global shutter; with a rolling shutter, ROLLING_SHUTTER_BANDS bands of rows, each
    rendered from where the camera is at its rows' readout time (the middle row at t)."""
    readout_s = plan.photometric.rolling_shutter_ms / 1000.0
    if readout_s <= 0:
        return world.render(plan.orbit.pose_at(t), plan.intrinsics)[0], 1
    height = plan.size[1]
    edges = np.linspace(0, height, ROLLING_SHUTTER_BANDS + 1).round().astype(int)
    out = None
    for lo, hi in itertools.pairwise(edges):
        row_time = t + ((lo + hi) / 2 / height - 0.5) * readout_s
        image = world.render(plan.orbit.pose_at(row_time), plan.intrinsics)[0]
        out = image.copy() if out is None else out
        out[lo:hi] = image[lo:hi]
    return out, ROLLING_SHUTTER_BANDS


def _ground_truth(
    plan: CapturePlan, fixed_pose: Matrix4, wrist_record: dict | None, clutter: list[dict]
) -> dict[str, Any]:
    manifest = plan.manifest
    world_from_base = plan.world_from_base
    frames = [
        {
            "index": i,
            "time_s": round(plan.frame_time(i), 6),
            "intrinsics": _intrinsics_dict(plan.intrinsics),
            "robot_base_from_camera": _rounded(plan.camera_pose(i)),
            "exposure_gain": round(float(plan.gains[i]), 6),
        }
        for i in range(plan.frames)
    ]
    if plan.white_balance is not None:
        for frame, gains in zip(frames, plan.white_balance, strict=True):
            frame["white_balance_rgb"] = [round(float(g), 6) for g in gains]
    objects = []
    for o in manifest.objects:
        base_from_obj = pose_to_matrix(o.initial_pose)
        objects.append(
            {
                "name": o.name,
                "asset": o.asset,
                "size_m": list(o.size_m),
                "movable": o.movable,
                "present_in_capture": not o.movable,
                "robot_base_from_object": _rounded(base_from_obj),
                "world_from_object": _rounded(world_from_base @ base_from_obj),
            }
        )
    return {
        "version": GROUND_TRUTH_VERSION,
        "seed": plan.seed,
        "robot": plan.robot.name,
        "capture_joint_positions": list(manifest.robot.capture_joint_positions),
        "textured_robot": plan.textured_robot,
        "low_light": plan.low_light,
        "motion_blur": plan.motion_blur,
        "fps": FPS,
        "size": list(plan.size),
        "pixel_convention": (
            "OpenCV: pixel centres at integer coordinates, u = fx*X/Z + cx; "
            "COLMAP's principal point is (cx + 0.5, cy + 0.5)"
        ),
        "camera_axes": "OpenCV: x right, y down, z forward",
        "world_from_robot_base": _rounded(world_from_base),
        "robot_base_from_world": _rounded(np.linalg.inv(world_from_base)),
        "frames": frames,
        "fixed_camera": {
            "intrinsics": _intrinsics_dict(manifest.cameras.fixed.intrinsics),
            "robot_base_from_camera": _rounded(fixed_pose),
        },
        "wrist_camera": wrist_record,
        "objects": objects,
        "static_clutter": clutter,
        "orbit": {
            "centre": list(plan.orbit.centre),
            "aim": list(plan.orbit.aim),
            "arc_deg": round(math.degrees(abs(plan.orbit.arc_rad)), 3),
        },
    } | ({} if plan.photometric.is_default else {"photometric": plan.photometric.changed()})


def _save_still(path: Path, rgb: npt.NDArray[np.uint8], plan: CapturePlan) -> None:
    """A deployment still as PNG, after the JPEG round trip the options ask for."""
    quality = plan.photometric.still_jpeg_quality
    _save_png(path, rgb if quality is None else jpeg_round_trip(rgb, quality))


def _save_png(path: Path, rgb: npt.NDArray[np.uint8]) -> None:
    from PIL import Image

    Image.fromarray(rgb).save(path, compress_level=6)
