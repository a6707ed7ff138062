"""Closed-loop evaluation of a policy in the job's twin: per episode a fresh pybullet world at an
initial layout; each control step renders the fixed and wrist cameras from the splat compositor
at the simulator's state, builds the observation exactly in the dataset's format, asks the
policy (`select_action`) for an action, applies it, and at the end the job's rubric judges the
rollout. Success rate with a Wilson interval, failures by rubric stage, per-episode videos and
machine time. Robot base frame, meters, radians, wxyz."""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import torch

from services.core.dataset_format import (
    ACTION,
    ENVIRONMENT_STATE,
    FRONT_IMAGE,
    POSE_FIELDS,
    STATE,
    WRIST_IMAGE,
)
from services.core.errors import InvalidInput
from services.core.manifest import Cameras
from services.core.scene import SceneDescription
from services.planner.sim.world import World
from services.planner.tamp.demos import randomise_objects
from services.planner.taskspec.recording import SimFrame, gripper_opening, record_frame
from services.planner.taskspec.rubric import Rubric, RubricResult, evaluate_rubric
from services.renderer.compose import FrameComposer, SceneSplats
from services.robots import get_robot

Array = npt.NDArray[np.float64]
# Seed sequences of held-out layouts are (seed, EVALUATION_SALT, i): source demos use
# (seed, shard, j) with small shard numbers and augmentation (seed, 0xA06, i).
EVALUATION_SALT = 0xE7A1
# Grey behind the splats, as the render stage draws it (services.dataset.render).
BACKGROUND_RGB = (0.6, 0.6, 0.6)
SETTLE_STEPS = 60  # the objects settle on the support after a layout is drawn, as in training


class Policy(Protocol):
    """What the evaluator drives: lerobot's policy interface. select_action takes a batch of
    one observation (the dataset's feature keys, images (1, 3, H, W) float in [0, 1], vectors
    (1, n) float32, "task": [str]) and returns an action (1, n_action) or (n_action,)."""

    def reset(self) -> None: ...

    def select_action(self, observation: dict[str, Any]) -> torch.Tensor: ...


class FeatureMismatch(InvalidInput):
    """A policy's input features do not match the job's cameras and state."""


@dataclass(frozen=True)
class Twin:
    """The job's twin as the evaluator uses it: the scene and rubric, the splats the dataset
    was rendered from, the cameras, the dataset's LeRobot features (meta/info.json
    "features"), its fps and task string. backend: the rasteriser ("auto": gsplat on CUDA,
    else numba)."""

    scene: SceneDescription
    rubric: Rubric
    splats: SceneSplats
    cameras: Cameras
    features: Mapping[str, Mapping[str, Any]]
    fps: int
    task: str
    backend: str = "auto"

    def __post_init__(self) -> None:
        missing = [k for k in (FRONT_IMAGE, WRIST_IMAGE, STATE, ACTION) if k not in self.features]
        if missing:
            raise ValueError(f"dataset features lack {missing}")
        if self.fps < 1 or 240 % self.fps:
            raise ValueError(f"fps must divide 240 (got {self.fps})")

    @property
    def size(self) -> tuple[int, int]:
        """Image (width, height) in pixels."""
        h, w, _ = self.features[FRONT_IMAGE]["shape"]
        return int(w), int(h)

    @property
    def action_space(self) -> str:
        """`ee` when the action is a TCP pose (x y z qw qx qy qz gripper), else `joint`."""
        return "ee" if list(self.features[ACTION]["names"])[:3] == ["x", "y", "z"] else "joint"

    @property
    def input_features(self) -> dict[str, tuple[int, ...]]:
        """Observation keys -> shapes as a policy sees them (images channels first)."""
        out = {}
        for key, spec in self.features.items():
            if not key.startswith("observation."):
                continue
            shape = tuple(int(v) for v in spec["shape"])
            image = spec["dtype"] in ("video", "image")
            out[key] = (shape[2], shape[0], shape[1]) if image else shape
        return out

    @staticmethod
    def read_features(dataset_root: str | Path) -> tuple[dict[str, Any], int]:
        """(features, fps) of a LeRobot dataset (its meta/info.json)."""
        info = json.loads((Path(dataset_root) / "meta" / "info.json").read_text())
        return info["features"], int(info["fps"])


@dataclass(frozen=True)
class Layout:
    """An episode's initial layout: each object's pose (xyz + wxyz), the arm (radians; None:
    the robot's home) and the gripper command (1 open .. 0 closed); seed: where it came from."""

    objects: Mapping[str, Sequence[float]]
    arm_q: Sequence[float] | None = None
    gripper_command: float = 1.0
    seed: tuple[int, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "objects": {k: [float(v) for v in p] for k, p in self.objects.items()},
            "arm_q": None if self.arm_q is None else [float(v) for v in self.arm_q],
            "gripper_command": float(self.gripper_command),
            "seed": list(self.seed),
        }


@dataclass(frozen=True)
class EpisodeResult:
    """One rollout: the rubric's verdict, control steps run, the video (None when not
    written), wall and CPU seconds."""

    index: int
    layout: Layout
    verdict: RubricResult
    steps: int
    video: Path | None
    wall_s: float
    cpu_s: float

    @property
    def success(self) -> bool:
        return self.verdict.success

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "success": self.success,
            "failed_stage": self.verdict.failed_stage,
            "reason": self.verdict.reason,
            "stages_passed": self.verdict.stages_passed,
            "steps": self.steps,
            "video": None if self.video is None else self.video.name,
            "seed": list(self.layout.seed),
            "wall_s": round(self.wall_s, 3),
        }


@dataclass(frozen=True)
class EvaluationReport:
    """Success rate over the episodes with its Wilson interval (z = 1.96), failures by rubric
    stage, machine time (wall and CPU seconds of the rollouts) and control steps per second."""

    episodes: list[EpisodeResult]
    confidence_z: float = 1.96
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.episodes) if self.episodes else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, len(self.episodes), self.confidence_z)

    @property
    def failures_by_stage(self) -> dict[str, int]:
        counts = Counter(e.verdict.failed_stage or "?" for e in self.episodes if not e.success)
        return dict(counts.most_common())

    @property
    def machine_s(self) -> float:
        return sum(e.wall_s for e in self.episodes)

    def to_json(self) -> dict[str, Any]:
        steps = sum(e.steps for e in self.episodes)
        lo, hi = self.interval
        return {
            "episodes": len(self.episodes),
            "successes": self.successes,
            "success_rate": self.success_rate,
            "wilson_interval": [round(lo, 4), round(hi, 4)],
            "failures_by_stage": self.failures_by_stage,
            "machine_s": round(self.machine_s, 3),
            "cpu_s": round(sum(e.cpu_s for e in self.episodes), 3),
            "control_steps": steps,
            "control_steps_per_s": round(steps / self.machine_s, 3) if self.machine_s else None,
            "per_episode": [e.to_json() for e in self.episodes],
            **self.extra,
        }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (successes of n); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def check_policy_features(policy_features: Mapping[str, Sequence[int]], twin: Twin) -> None:
    """Raise FeatureMismatch (naming both lists) unless the policy's input features (key ->
    shape, images channels first) are exactly the twin's observation features."""
    want = {k: tuple(int(v) for v in s) for k, s in twin.input_features.items()}
    got = {k: tuple(int(v) for v in s) for k, s in policy_features.items()}
    if got != want:
        raise FeatureMismatch(
            f"policy input features {sorted(got.items())} do not match the job's "
            f"{sorted(want.items())}",
            errors=[{"path": "checkpoint.input_features", "message": "not the job's features"}],
        )


def held_out_layouts(
    scene: SceneDescription,
    n: int,
    *,
    seed: int,
    exclude: Collection[Sequence[int]] = (),
    min_object_gap_m: float = 0.02,
) -> list[Layout]:
    """n initial layouts drawn from the scene's randomisation regions as the training demos
    drew theirs (randomise_objects, then SETTLE_STEPS of settling), layout i from seed
    sequence (seed, EVALUATION_SALT, i). A seed in `exclude` (the training episodes' seeds) is
    skipped, so held-out layouts are disjoint from training by construction."""
    taken = {tuple(int(v) for v in s) for s in exclude}
    out: list[Layout] = []
    i = 0
    with World(scene) as world:
        start = world.get_state()
        while len(out) < n:
            seq = (int(seed), EVALUATION_SALT, i)
            i += 1
            if seq in taken:
                continue
            world.set_state(start)
            if not randomise_objects(world, np.random.default_rng(seq), min_object_gap_m):
                continue
            world.step(SETTLE_STEPS)
            poses = {}
            for name in world.object_names:
                pos, wxyz = world.object_pose(name)
                poses[name] = [*pos.tolist(), *wxyz.tolist()]
            out.append(Layout(poses, seed=seq))
    return out


class ClosedLoop:
    """Rollouts in the twin: a fresh World per episode (Bullet's caches otherwise carry one
    episode into the next), the FrameComposer at the dataset's image size."""

    def __init__(self, twin: Twin) -> None:
        self.twin = twin
        self.composer = FrameComposer(
            twin.splats,
            get_robot(twin.scene.robot.name),
            twin.cameras,
            size=twin.size,
            backend=twin.backend,
            background_rgb=BACKGROUND_RGB,
            images_only=True,  # as the render stage draws the dataset's frames
        )
        self.robot = self.composer.robot
        self.per_step = 240 // twin.fps
        self.object_names = [o.name for o in twin.scene.objects]
        env = twin.features.get(ENVIRONMENT_STATE)
        if env is not None:
            expected = [f"{o}.{f}" for o in self.object_names for f in POSE_FIELDS]
            if list(env["names"]) != expected:
                raise FeatureMismatch(
                    f"{ENVIRONMENT_STATE} names {list(env['names'])} are not the scene's "
                    f"objects {expected}"
                )

    def observe(self, world: World) -> dict[str, Any]:
        """The observation of the world now, in the dataset's format with a batch of one."""
        q = world.get_arm()
        opening = gripper_opening(world)
        poses = {n: world.object_pose(n) for n in self.object_names}
        front, wrist = self.composer.render_frame(q, opening, poses)
        obs: dict[str, Any] = {
            FRONT_IMAGE: _image_tensor(front),
            WRIST_IMAGE: _image_tensor(wrist),
            STATE: torch.tensor([[*q, opening]], dtype=torch.float32),
            "task": [self.twin.task],
        }
        if ENVIRONMENT_STATE in self.twin.features:
            flat = [v for n in self.object_names for v in (*poses[n][0], *poses[n][1])]
            obs[ENVIRONMENT_STATE] = torch.tensor([flat], dtype=torch.float32)
        return obs

    def rollout(
        self,
        policy: Policy,
        layout: Layout,
        *,
        max_steps: int,
        index: int = 0,
        video: Path | None = None,
        torch_seed: int = 0,
    ) -> EpisodeResult:
        """Run `policy` for max_steps control steps (1/fps s each: the gripper command, the
        arm target interpolated linearly over the step at 240 Hz, as the training episodes
        were executed) from `layout`, then judge it with the rubric. video: an mp4 of the
        front and wrist views side by side."""
        wall0, cpu0 = time.perf_counter(), time.process_time()
        torch.manual_seed(torch_seed)
        policy.reset()
        frames_rgb: list[np.ndarray] = []
        with World(self.twin.scene) as world:
            self._place(world, layout)
            target = world.get_arm()
            sim_frames: list[SimFrame] = [record_frame(world, 0.0)]
            steps = 0
            for step in range(max_steps):
                obs = self.observe(world)
                if video is not None:
                    frames_rgb.append(_side_by_side(obs))
                with torch.no_grad():
                    action = policy.select_action(obs)
                action = np.asarray(torch.as_tensor(action).detach().cpu(), np.float64).reshape(-1)
                target = self._apply(world, action, target)
                sim_frames.append(record_frame(world, (step + 1) / self.twin.fps))
                steps += 1
            if video is not None:
                frames_rgb.append(_side_by_side(self.observe(world)))
        verdict = evaluate_rubric(self.twin.rubric, sim_frames, self.twin.scene)
        if video is not None:
            write_video(video, frames_rgb, self.twin.fps)
        return EpisodeResult(
            index,
            layout,
            verdict,
            steps,
            video,
            time.perf_counter() - wall0,
            time.process_time() - cpu0,
        )

    def _place(self, world: World, layout: Layout) -> None:
        state = world.get_state()
        for i, name in enumerate(world.object_names):
            state.object_poses[i] = np.asarray(layout.objects[name], dtype=np.float64)
            state.object_velocities[i] = 0.0
        world.set_state(state)
        arm = self.robot.home if layout.arm_q is None else layout.arm_q
        world.set_arm(arm)
        world.set_gripper(float(layout.gripper_command))

    def _apply(self, world: World, action: Array, previous: Array) -> Array:
        """Apply one action; returns the arm target (radians) it commanded."""
        n = len(self.robot.arm_joints)
        if self.twin.action_space == "ee":
            wxyz = action[3:7] / max(np.linalg.norm(action[3:7]), 1e-12)
            target = world.inverse_kinematics(action[:3], wxyz, seed=previous).joint_positions
        else:
            target = action[:n]
        world.set_gripper(float(np.clip(action[-1], 0.0, 1.0)))
        for k in range(1, self.per_step + 1):
            world.command_arm(previous + (target - previous) * (k / self.per_step))
            world.step(1)
        return np.asarray(target, dtype=np.float64)


def evaluate_policy(
    twin: Twin,
    policy: Policy,
    layouts: Sequence[Layout],
    *,
    max_steps: int,
    video_dir: Path | None = None,
    seed: int = 0,
    policy_features: Mapping[str, Sequence[int]] | None = None,
    first_index: int = 0,
) -> EvaluationReport:
    """Closed-loop rollouts of `policy` from each layout (episode i seeds torch with (seed, i)
    so a stochastic policy is deterministic given its checkpoint and seed). policy_features:
    the checkpoint's input features, checked against the twin first (FeatureMismatch).
    video_dir: episode_{i:03d}.mp4 per episode. first_index: the index of layouts[0] in the
    whole evaluation (a shard of it), so episode i is the same whichever shard runs it."""
    if max_steps < 1:
        raise ValueError("max_steps must be >= 1")
    if policy_features is not None:
        check_policy_features(policy_features, twin)
    loop = ClosedLoop(twin)
    if video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    results = []
    for i, layout in enumerate(layouts, start=first_index):
        video = None if video_dir is None else Path(video_dir) / f"episode_{i:03d}.mp4"
        torch_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
        results.append(
            loop.rollout(
                policy, layout, max_steps=max_steps, index=i, video=video, torch_seed=torch_seed
            )
        )
    return EvaluationReport(results, extra={"seed": seed, "max_steps": max_steps})


def lerobot_input_features(policy: Any) -> dict[str, tuple[int, ...]]:
    """A lerobot policy's input features (config.input_features) as key -> shape."""
    return {k: tuple(int(v) for v in f.shape) for k, f in policy.config.input_features.items()}


class LerobotPolicy:
    """A lerobot policy with its processor pipelines (lerobot >= 0.4 normalises outside the
    model): select_action = postprocessor(policy.select_action(preprocessor(observation)))."""

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any) -> None:
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        self.policy.eval()

    @classmethod
    def from_pretrained(cls, path: str | Path, *, device: str = "cpu") -> LerobotPolicy:
        """A checkpoint's pretrained_model/ folder (config, weights, processors); offline."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        config = PreTrainedConfig.from_pretrained(str(path))
        config.device = device
        policy = get_policy_class(config.type).from_pretrained(str(path), config=config)
        pre, post = make_pre_post_processors(config, pretrained_path=str(path))
        return cls(policy, pre, post)

    @property
    def input_features(self) -> dict[str, tuple[int, ...]]:
        return lerobot_input_features(self.policy)

    def reset(self) -> None:
        self.policy.reset()

    def select_action(self, observation: dict[str, Any]) -> torch.Tensor:
        return self.postprocessor(self.policy.select_action(self.preprocessor(observation)))


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int) -> Path:
    """An h264 mp4 of uint8 (H, W, 3) frames (even sizes: the frames are padded)."""
    import av

    h, w = frames[0].shape[:2]
    h2, w2 = h + h % 2, w + w % 2
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w2, h2, "yuv420p"
        for rgb in frames:
            padded = np.zeros((h2, w2, 3), np.uint8)
            padded[:h, :w] = rgb
            for packet in stream.encode(av.VideoFrame.from_ndarray(padded, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _image_tensor(rgb: np.ndarray) -> torch.Tensor:
    """uint8 (H, W, 3) -> float32 (1, 3, H, W) in [0, 1], as LeRobotDataset returns frames."""
    return torch.from_numpy(rgb).permute(2, 0, 1).unsqueeze(0).float().div(255.0)


def _side_by_side(obs: Mapping[str, Any]) -> np.ndarray:
    tiles = [
        (obs[k][0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        for k in (FRONT_IMAGE, WRIST_IMAGE)
    ]
    return np.concatenate(tiles, axis=1)


__all__ = [
    "BACKGROUND_RGB",
    "EVALUATION_SALT",
    "ClosedLoop",
    "EpisodeResult",
    "EvaluationReport",
    "FeatureMismatch",
    "Layout",
    "LerobotPolicy",
    "Policy",
    "Twin",
    "check_policy_features",
    "evaluate_policy",
    "held_out_layouts",
    "lerobot_input_features",
    "wilson_interval",
    "write_video",
]
