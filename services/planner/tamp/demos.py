"""Source demonstrations: per episode, re-randomise the objects inside their regions
(seeded by the episode index), solve the first feasible skeleton with the particle
optimiser, refine it into timed segments, execute it open loop in pybullet, keep it when the
rubric passes, and count every failure by reason. Demos are written as compact npz files
with a report.json. Robot base frame, meters, radians, wxyz."""

from __future__ import annotations

import itertools
import json
import math
import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.core.scene import SceneDescription
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.domain import Skeleton, enumerate_skeletons
from services.planner.tamp.execute import OPERATORS, Execution, execute_segments
from services.planner.tamp.particles import (
    ParticleOptimiser,
    ParticleParams,
    footprint_corners,
    footprints_overlap,
)
from services.planner.tamp.placements import sample_region_poses
from services.planner.tamp.refine import MotionParams, refine_candidate
from services.planner.tamp.spheres import robot_link_spheres
from services.planner.taskspec import evaluate_rubric, initial_state, object_types
from services.planner.taskspec.recording import record_frame
from services.planner.taskspec.spec import TaskSpec
from services.robots.kinematics import RobotKinematics

Array = npt.NDArray[np.float64]
DEMO_FORMAT_VERSION = 1
SIM_HZ = 240


@dataclass(frozen=True)
class TampParams:
    """Everything the source-demo generator decides. attempts_per_demo bounds the episodes
    tried per requested demo (the shard fails its quota with a report when spent).
    executions_per_episode: how many refined candidates one episode may execute; a
    candidate whose open-loop rollout fails (empty grasp, rubric) hands over to the next one
    from the same settled layout, and the failed rollout is counted under `retries`.
    particle_rounds: particle solves per skeleton while no candidate survives refinement."""

    particles: ParticleParams = field(default_factory=ParticleParams)
    motion: MotionParams = field(default_factory=MotionParams)
    max_skeletons: int = 3
    max_skeleton_length: int = 12
    attempts_per_demo: float = 3.0
    settle_steps: int = 200
    release_steps: int = 96
    hold_steps: int = 12
    randomise: bool = True
    min_object_gap_m: float = 0.02
    executions_per_episode: int = 3
    particle_rounds: int = 2

    def __post_init__(self) -> None:
        if min(self.max_skeletons, self.executions_per_episode, self.particle_rounds) < 1:
            raise ValueError(
                "max_skeletons, executions_per_episode and particle_rounds must be >= 1"
            )
        if self.attempts_per_demo < 1:
            raise ValueError("attempts_per_demo must be >= 1")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class SourceDemo:
    """One recorded episode, a frame every 1/fps s. arm_q / arm_target (T, n) radians
    (measured / commanded), gripper_command (T,) open fraction commanded, gripper_opening
    (T,) measured, ee_pose (T, 7) TCP xyz + wxyz, object_poses (T, O, 7) in object_names
    order, operator (T,) index into OPERATORS, step (T,) skeleton step index. initial_poses
    (O, 7) after randomisation and settling."""

    episode: int
    seed: list[int]
    fps: int
    t: Array
    arm_q: Array
    arm_target: Array
    gripper_command: Array
    gripper_opening: Array
    ee_pose: Array
    object_names: tuple[str, ...]
    object_poses: Array
    operator: npt.NDArray[np.int16]
    step: npt.NDArray[np.int16]
    skeleton: str
    initial_poses: Array

    def __len__(self) -> int:
        return len(self.t)

    def save(self, path: Path) -> None:
        """Write as one compressed npz (arrays plus a JSON header)."""
        header = {
            "version": DEMO_FORMAT_VERSION,
            "episode": self.episode,
            "seed": list(self.seed),
            "fps": self.fps,
            "object_names": list(self.object_names),
            "operators": list(OPERATORS),
            "skeleton": self.skeleton,
        }
        arrays = {
            k: getattr(self, k)
            for k in (
                "t",
                "arm_q",
                "arm_target",
                "gripper_command",
                "gripper_opening",
                "ee_pose",
                "object_poses",
                "operator",
                "step",
                "initial_poses",
            )
        }
        with open(path, "wb") as f:
            np.savez_compressed(f, header=np.array(json.dumps(header, sort_keys=True)), **arrays)

    @staticmethod
    def load(path: Path) -> SourceDemo:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            if header.get("version") != DEMO_FORMAT_VERSION:
                raise ValueError(f"{path}: demo format {header.get('version')} is not supported")
            arrays = {k: data[k] for k in data.files if k != "header"}
        return SourceDemo(
            episode=header["episode"],
            seed=header["seed"],
            fps=header["fps"],
            object_names=tuple(header["object_names"]),
            skeleton=header["skeleton"],
            **arrays,
        )


def demo_from_execution(
    execution: Execution,
    *,
    episode: int,
    seed: list[int],
    fps: int,
    skeleton: str,
    initial_poses: Array,
) -> SourceDemo:
    frames = execution.frames
    names = tuple(frames[0].objects)
    op_index = {name: i for i, name in enumerate(OPERATORS)}
    return SourceDemo(
        episode=episode,
        seed=seed,
        fps=fps,
        t=np.array([f.t for f in frames]),
        arm_q=np.array([f.arm_positions for f in frames]),
        arm_target=np.asarray(execution.frame_targets),
        gripper_command=np.asarray(execution.frame_gripper, dtype=np.float64),
        gripper_opening=np.array([f.gripper_opening for f in frames]),
        ee_pose=np.array([[*f.tcp[0], *f.tcp[1]] for f in frames]),
        object_names=names,
        object_poses=np.array(
            [[[*f.objects[n][0], *f.objects[n][1]] for n in names] for f in frames]
        ),
        operator=np.array([op_index[o] for o in execution.operators], dtype=np.int16),
        step=np.asarray(execution.steps, dtype=np.int16),
        skeleton=skeleton,
        initial_poses=initial_poses,
    )


@dataclass
class TampReport:
    """What one generator run did: attempts, successes, failures by reason (category:
    detail counts too), seconds per phase, OMPL time per planned segment and the wall time
    per valid demo."""

    requested: int
    attempts: int = 0
    successes: int = 0
    failures: Counter = field(default_factory=Counter)
    failure_examples: dict[str, str] = field(default_factory=dict)
    retries: Counter = field(default_factory=Counter)
    first_rollout_successes: int = 0
    phase_s: dict[str, float] = field(default_factory=dict)
    segment_planning_s: list[float] = field(default_factory=list)
    demo_wall_s: list[float] = field(default_factory=list)
    skeletons: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def fail(self, category: str, detail: str) -> None:
        self.failures[category] += 1
        self.failure_examples.setdefault(category, detail)

    def retry(self, category: str) -> None:
        """A rollout that failed while the episode went on with its next candidate."""
        self.retries[category] += 1

    def add_time(self, phase: str, seconds: float) -> None:
        self.phase_s[phase] = self.phase_s.get(phase, 0.0) + seconds

    def to_json(self) -> dict[str, Any]:
        seg = sorted(self.segment_planning_s)

        def pct(p: float) -> float | None:
            return seg[min(len(seg) - 1, math.ceil(p * len(seg)) - 1)] if seg else None

        return {
            "requested": self.requested,
            "attempts": self.attempts,
            "successes": self.successes,
            "success_rate": self.successes / self.attempts if self.attempts else 0.0,
            "failure_reasons": dict(self.failures.most_common()),
            "failure_examples": self.failure_examples,
            "retried_rollouts": dict(self.retries.most_common()),
            "first_rollout_success_rate": (
                self.first_rollout_successes / self.attempts if self.attempts else 0.0
            ),
            "phase_s": {k: round(v, 4) for k, v in sorted(self.phase_s.items())},
            "planning_s_per_valid_demo": (
                round(self.wall_s / self.successes, 4) if self.successes else None
            ),
            "demo_wall_s_median": (
                round(statistics.median(self.demo_wall_s), 4) if self.demo_wall_s else None
            ),
            "segment_planning_s": {
                "count": len(seg),
                "median": statistics.median(seg) if seg else None,
                "p95": pct(0.95),
            },
            "skeletons": self.skeletons,
            "wall_s": round(self.wall_s, 3),
        }


def randomise_objects(
    world: World, rng: np.random.Generator, min_gap_m: float, tries: int = 50
) -> bool:
    """Move every object with a randomisation region to a fresh pose in it, footprints at
    least min_gap_m apart. False when no layout was found in `tries` draws."""
    scene = world.scene
    for _ in range(tries):
        placed: list[Array] = []
        poses = {}
        ok = True
        for obj in scene.objects:
            pose = sample_region_poses(obj, None, 1, rng)
            pos, wxyz = pose.positions[0], pose.orientations_wxyz[0]
            grown = np.asarray(obj.size_m) + min_gap_m
            corners = footprint_corners(pos[None], wxyz[None], grown)[0]
            if any(footprints_overlap(corners[None], c[None])[0] for c in placed):
                ok = False
                break
            placed.append(corners)
            poses[obj.name] = (pos, wxyz)
        if ok:
            state = world.get_state()
            for i, name in enumerate(world.object_names):
                pos, wxyz = poses[name]
                state.object_poses[i] = [*pos, *wxyz]
                state.object_velocities[i] = 0.0
            world.set_state(state)
            return True
    return False


def rubric_consistent(skeletons: tuple[Skeleton, ...], spec: TaskSpec) -> tuple[Skeleton, ...]:
    """The skeletons whose picks follow the order of the rubric's grasp stages (the rubric
    is evaluated in order, so a plan that moves the peach before the banana cannot pass a
    banana-then-peach rubric), in their original order."""
    order = list(
        dict.fromkeys(stage.args[0] for stage in spec.rubric.stages if stage.checker == "grasped")
    )
    out = []
    for skeleton in skeletons:
        picks = [s.arg("obj") for s in skeleton.steps if s.operator == "Pick"]
        ranked = [o for o in picks if o in order]
        if ranked == [o for o in order if o in ranked]:
            out.append(skeleton)
    return tuple(out)


class SourceDemoGenerator:
    """Generates source demos for one scene and task spec; holds the pybullet world, the
    collision checker and the particle optimiser across episodes. Use as a context manager."""

    def __init__(
        self,
        scene: SceneDescription,
        spec: TaskSpec,
        *,
        params: TampParams = TampParams(),
        fps: int = 20,
    ) -> None:
        if SIM_HZ % fps:
            raise ValueError(f"fps must divide {SIM_HZ} (got {fps})")
        self.scene, self.spec, self.params, self.fps = scene, spec, params, fps
        self.types = object_types(scene)
        t0 = time.perf_counter()
        search = enumerate_skeletons(
            initial_state(scene),
            spec.goals,
            self.types,
            max_length=params.max_skeleton_length,
            limit=params.max_skeletons,
        )
        self.skeleton_s = time.perf_counter() - t0
        self.skeletons: tuple[Skeleton, ...] = rubric_consistent(search.skeletons, spec)
        self.skeleton_reason = search.reason
        if search.skeletons and not self.skeletons:
            self.skeleton_reason = (
                f"none of {len(search.skeletons)} skeletons picks objects in the rubric's order"
            )
        self.world = World(scene)
        try:
            self._start = self.world.get_state()
            self.checker = CollisionChecker(self.world)
            kin = RobotKinematics(self.world.robot)
            hand = [name for name in kin.link_names if self._is_hand(name)]
            self.optimiser = ParticleOptimiser(
                kin,
                robot_link_spheres(self.world.robot),
                self.checker.joint_limits,
                params.particles,
                hand_links=hand,
            )
        except BaseException:
            self.close()
            raise

    def _fresh_world(self, state) -> World:
        self.world.close()
        self.world = World(self.scene)
        self.world.set_state(state)
        return self.world

    def _is_hand(self, link: str) -> bool:
        return link in set(self.world.hand_links)

    def close(self) -> None:
        for part in ("checker", "world"):
            obj = getattr(self, part, None)
            if obj is not None:
                obj.close()

    def __enter__(self) -> SourceDemoGenerator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def episode(self, index: int, seed: list[int], report: TampReport) -> SourceDemo | None:
        """Try episode `index` (its randomness from `seed`): a SourceDemo when it passes the
        rubric, else None with the failure counted in `report`."""
        prm = self.params
        t_start = time.perf_counter()
        rng = np.random.default_rng(seed)
        report.attempts += 1
        if not self.skeletons:
            report.fail("no_skeleton", self.skeleton_reason or "no skeleton")
            return None
        world = self.world
        world.set_state(self._start)
        if prm.randomise and not randomise_objects(world, rng, prm.min_object_gap_m):
            report.fail("randomisation", "no non-overlapping object layout in 50 draws")
            return None
        world.step(60)  # objects settle on the support
        settled = world.get_state()
        rollouts, dirty = 0, False
        poses = {name: world.object_pose(name) for name in world.object_names}
        initial = np.array([[*poses[n][0], *poses[n][1]] for n in world.object_names])
        for name, pose in poses.items():
            self.checker.set_object_pose(name, *pose)
        reasons: list[tuple[str, str]] = []
        # A fresh particle round when every candidate of the last failed the exact checks
        # (the sphere model lets close calls through); then the next, longer skeleton.
        for skeleton, _round in itertools.product(self.skeletons, range(prm.particle_rounds)):
            t0 = time.perf_counter()
            solution = self.optimiser.solve(skeleton, self.scene, poses, self.types, rng)
            report.add_time("particles", time.perf_counter() - t0)
            if not solution.success:
                reasons.append(("infeasible_skeleton", solution.reason))
                continue
            for c, candidate in enumerate(solution.candidates):
                if dirty:
                    # The last candidate's rollout failed and left the arm and objects
                    # elsewhere; refine and execute this one from the settled layout again,
                    # in a new world (no contact or solver state carried over).
                    world, dirty = self._fresh_world(settled), False
                refined = refine_candidate(
                    world,
                    self.checker,
                    solution.manipulations,
                    candidate,
                    params=prm.motion,
                    rng_seed=int(rng.integers(2**31)) + c,
                    home_step=len(skeleton),
                )
                for phase, seconds in refined.timings.items():
                    report.add_time(phase, seconds)
                report.segment_planning_s.extend(refined.segment_planning_s)
                if not refined.success:
                    reasons.append((refined.failure, refined.reason))
                    continue
                rollouts, dirty = rollouts + 1, True
                last_try = rollouts >= prm.executions_per_episode
                t0 = time.perf_counter()
                execution = execute_segments(
                    world,
                    refined.segments,
                    record_every=SIM_HZ // self.fps,
                    settle_steps=prm.settle_steps,
                    hold_steps=prm.hold_steps,
                    release_steps=prm.release_steps,
                )
                report.add_time("execution", time.perf_counter() - t0)
                if execution.success:
                    t0 = time.perf_counter()
                    verdict = evaluate_rubric(self.spec.rubric, execution.frames, self.scene)
                    report.add_time("rubric", time.perf_counter() - t0)
                    failure = (
                        None
                        if verdict.success
                        else ("rubric", f"{verdict.failed_stage}: {verdict.reason}")
                    )
                else:
                    failure = (execution.status, execution.reason)
                if failure is not None:
                    if last_try:
                        report.fail(*failure)
                        return None
                    report.retry(failure[0])
                    reasons.append(failure)
                    continue
                report.successes += 1
                report.first_rollout_successes += rollouts == 1
                report.demo_wall_s.append(time.perf_counter() - t_start)
                if str(skeleton) not in report.skeletons:
                    report.skeletons.append(str(skeleton))
                return demo_from_execution(
                    execution,
                    episode=index,
                    seed=list(seed),
                    fps=self.fps,
                    skeleton=str(skeleton),
                    initial_poses=initial,
                )
        # The first skeleton's failure is the telling one (later ones are longer detours).
        kind, detail = reasons[0] if reasons else ("no_candidate", "no candidate")
        report.fail(kind, detail)
        return None


def generate_source_demos(
    scene: SceneDescription,
    spec: TaskSpec,
    *,
    demos: int,
    seed: int,
    shard: int = 0,
    params: TampParams = TampParams(),
    fps: int = 20,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[SourceDemo], TampReport]:
    """Up to `demos` rubric-passing demos; episode j of shard k draws its randomness from
    seed sequence (seed, k, j), so a shard's output does not depend on where it runs. Stops
    after ceil(demos * attempts_per_demo) episodes. progress(successes, attempts) is called
    after each episode."""
    if demos < 0:
        raise ValueError("demos must be >= 0")
    report = TampReport(requested=demos)
    out: list[SourceDemo] = []
    t0 = time.perf_counter()
    with SourceDemoGenerator(scene, spec, params=params, fps=fps) as gen:
        report.add_time("skeleton_search", gen.skeleton_s)
        budget = math.ceil(demos * params.attempts_per_demo)
        j = 0
        while len(out) < demos and j < budget:
            demo = gen.episode(j, [seed, shard, j], report)
            if demo is not None:
                out.append(demo)
            j += 1
            if progress is not None:
                progress(len(out), j)
    report.wall_s = time.perf_counter() - t0
    return out, report


def replay_demo(world: World, demo: SourceDemo, *, settle_steps: int = 0) -> list:
    """Re-execute a recorded demo open loop in `world`: objects at demo.initial_poses, the
    arm at its first recorded configuration, then per frame interval the commanded arm
    target interpolated linearly and the recorded gripper command. Returns the SimFrames
    (one per recorded frame, same times) for rubric evaluation."""
    if tuple(world.object_names) != tuple(demo.object_names):
        raise ValueError(f"demo objects {demo.object_names} != world {world.object_names}")
    state = world.get_state()
    state.object_poses[:] = demo.initial_poses
    state.object_velocities[:] = 0.0
    world.set_state(state)
    world.set_arm(demo.arm_q[0])
    world.command_arm(demo.arm_q[0])
    world.set_gripper(float(demo.gripper_command[0]))
    per_frame = SIM_HZ // demo.fps
    frames = [record_frame(world, float(demo.t[0]))]
    for i in range(1, len(demo)):
        world.set_gripper(float(demo.gripper_command[i]))
        a, b = demo.arm_target[i - 1], demo.arm_target[i]
        for k in range(1, per_frame + 1):
            world.command_arm(a + (b - a) * (k / per_frame))
            world.step(1)
        frames.append(record_frame(world, float(demo.t[i])))
    if settle_steps:
        world.step(settle_steps)
    return frames


def no_plan_message(spec: TaskSpec, report: TampReport) -> str:
    """The job failure text when the planner found nothing."""
    goals = ", ".join(str(g) for g in spec.goals)
    reasons = "; ".join(
        f"{k} x{v} (e.g. {report.failure_examples.get(k, '')})"
        for k, v in report.failures.most_common()
    )
    return f"no feasible plan for goal {goals}: reasons {reasons or 'none recorded'}"


__all__ = [
    "SourceDemo",
    "SourceDemoGenerator",
    "TampParams",
    "TampReport",
    "generate_source_demos",
    "no_plan_message",
    "randomise_objects",
    "replay_demo",
]
