"""MimicGen-style augmentation trials: per trial, re-randomise the objects (seeded by the
trial index), for each subtask pick the source demo whose reference object sat nearest,
carry its end-effector segment rigidly into the new object frame, join segments with
collision-checked bridges (OMPL when the straight joint line collides), convert to joint
targets by IK with continuity, execute in pybullet, and accept when the rubric passes and
the plausibility filter finds nothing. Robot base frame, meters, radians, wxyz."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.geometry import pose_matrix, yaw_of
from services.core.scene import SceneDescription
from services.planner.augment.plausibility import PlausibilityParams, check_plausibility
from services.planner.augment.subtasks import Subtask, segment_subtasks
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.demos import SIM_HZ, SourceDemo, randomise_objects
from services.planner.tamp.execute import OPERATORS
from services.planner.tamp.motion import densify, plan_joint_path
from services.planner.tamp.particles import matrix_pose
from services.planner.tamp.timing import time_parameterize
from services.planner.taskspec import evaluate_rubric
from services.planner.taskspec.recording import SimFrame, record_frame
from services.planner.taskspec.spec import TaskSpec
from services.planner.taskspec.vocabulary import is_rounded

Array = npt.NDArray[np.float64]
# Trial seeds are (job seed, AUGMENT_SALT, trial index): disjoint from the TAMP episodes'.
AUGMENT_SALT = 0xA06
MOVE_FREE, MOVE_HOLDING = OPERATORS.index("MoveFree"), OPERATORS.index("MoveHolding")


@dataclass(frozen=True)
class AugmentParams:
    """How trials are built and judged. yaw_weight_m: meters of nearest-neighbour distance
    per radian of heading difference. in_hand_weight: for a place subtask, meters of
    distance per meter of difference between the source's and this trial's object-in-hand
    pose (rotations at yaw_weight_m per radian): a carried place segment puts the object
    exactly where the source's was only when it is held the same way. max_joint_step:
    largest per-frame joint change IK may make, as a fraction of (velocity limit / fps)."""

    yaw_weight_m: float = 0.05
    in_hand_weight: float = 3.0
    source_tries: int = 3
    max_joint_step: float = 1.0
    bridge_velocity_fraction: float = 0.6
    bridge_holding_fraction: float = 0.35
    acceleration_rad_s2: float = 3.0
    holding_acceleration_rad_s2: float = 1.5
    settle_frames: int = 10
    min_object_gap_m: float = 0.02
    line_step_rad: float = 0.02
    motion_time_limit_s: float = 1.0
    plausibility: PlausibilityParams = field(default_factory=PlausibilityParams)

    def __post_init__(self) -> None:
        if self.yaw_weight_m < 0 or self.max_joint_step <= 0 or self.settle_frames < 0:
            raise ValueError("yaw_weight_m >= 0, max_joint_step > 0, settle_frames >= 0")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class AugmentReport:
    """Trials run, accepted, rejections by reason (category counts and an example each,
    plus the rubric stage that failed), seconds per phase."""

    trials: int = 0
    accepted: int = 0
    rejections: Counter = field(default_factory=Counter)
    rejection_examples: dict[str, str] = field(default_factory=dict)
    rubric_stages: Counter = field(default_factory=Counter)
    phase_s: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0

    def reject(self, category: str, detail: str) -> None:
        self.rejections[category] += 1
        self.rejection_examples.setdefault(category, detail)

    def add_time(self, phase: str, seconds: float) -> None:
        self.phase_s[phase] = self.phase_s.get(phase, 0.0) + seconds

    def to_json(self) -> dict[str, Any]:
        return {
            "trials": self.trials,
            "accepted": self.accepted,
            "acceptance_rate": self.accepted / self.trials if self.trials else 0.0,
            "rejections_by_reason": dict(self.rejections.most_common()),
            "rejection_examples": self.rejection_examples,
            "rubric_stage_failures": dict(self.rubric_stages.most_common()),
            "phase_s": {k: round(v, 4) for k, v in sorted(self.phase_s.items())},
            "seconds_per_accepted": (
                round(self.wall_s / self.accepted, 4) if self.accepted else None
            ),
            "wall_s": round(self.wall_s, 3),
        }


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _held_pose(demo: SourceDemo, frame: int, i_obj: int) -> Array:
    """TCP-from-object (4, 4) of object i_obj in `demo` at `frame`."""
    obj, ee = demo.object_poses[frame, i_obj], demo.ee_pose[frame]
    return np.linalg.inv(pose_matrix(ee[:3], ee[3:])) @ pose_matrix(obj[:3], obj[3:])


def _pose_difference(a: Array, b: Array, meters_per_rad: float) -> float:
    """Translation distance (m) + meters_per_rad x rotation angle between 4x4 poses."""
    r = a[:3, :3].T @ b[:3, :3]
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])) + meters_per_rad * angle


def symmetric_frame(
    source: tuple[Array, Array], new: tuple[Array, Array], symmetry_rad: float | None
) -> Array:
    """The new object frame (4x4) to carry a segment into: the new pose, its heading turned
    by a multiple of symmetry_rad (the object looks the same) to stay nearest the source's
    heading; symmetry_rad None keeps only the new position (round receptacles)."""
    if symmetry_rad is None:
        out = pose_matrix(*source)
        out[:3, 3] = new[0]
        return out
    src_yaw, new_yaw = yaw_of(source[1]), yaw_of(new[1])
    delta = _wrap(new_yaw - src_yaw)
    k = round(delta / symmetry_rad)
    turn = Rotation.from_euler("z", -k * symmetry_rad)
    w, x, y, z = new[1]
    rot = turn * Rotation.from_quat([x, y, z, w])
    out = np.eye(4)
    out[:3, :3] = rot.as_matrix()
    out[:3, 3] = new[0]
    return out


def object_symmetry(scene: SceneDescription, name: str, kind: str) -> float | None:
    """Heading symmetry used when carrying a segment relative to object `name`: None
    (position only) for a place target (where it is matters, not its heading) and for round
    things with a square footprint (a peach); pi/2 for other square footprints, pi for
    elongated boxes; 2 pi (no folding: the heading is carried in full) for elongated
    irregular things (a banana is not symmetric under a half turn)."""
    if kind == "place":
        return None
    obj = scene.object(name)
    sx, sy = obj.size_m[0], obj.size_m[1]
    square = abs(sx - sy) < 0.005
    if square:
        return None if is_rounded(obj) else math.pi / 2
    return math.pi if obj.category == "block" else 2 * math.pi


@dataclass(frozen=True)
class Rejection:
    """Why a trial was not built (before execution)."""

    category: str
    detail: str


class Augmenter:
    """Runs augmentation trials for one scene, task spec and set of source demos. Holds the
    pybullet world and collision checker; use as a context manager."""

    def __init__(
        self,
        scene: SceneDescription,
        spec: TaskSpec,
        sources: Sequence[SourceDemo],
        *,
        params: AugmentParams = AugmentParams(),
    ) -> None:
        if not sources:
            raise ValueError("augmentation needs at least one source demo")
        skeletons = Counter(d.skeleton for d in sources)
        self.skeleton = skeletons.most_common(1)[0][0]
        self.sources = [d for d in sources if d.skeleton == self.skeleton]
        self.subtasks = [segment_subtasks(d) for d in self.sources]
        self.template = self.subtasks[0]
        self.fps = self.sources[0].fps
        if any(d.fps != self.fps for d in self.sources):
            raise ValueError("source demos disagree on fps")
        self.scene, self.spec, self.params = scene, spec, params
        self.manipulated = frozenset(spec.rubric.manipulated())
        self.world = World(scene)
        try:
            self.checker = CollisionChecker(self.world)
            if tuple(self.world.object_names) != tuple(self.sources[0].object_names):
                raise ValueError("source demos were recorded in another scene")
        except BaseException:
            self.close()
            raise
        robot = self.world.robot
        self.v_max = np.asarray(robot.joint_velocity_limits, dtype=np.float64)

    def close(self) -> None:
        for part in ("checker", "world"):
            obj = getattr(self, part, None)
            if obj is not None:
                obj.close()

    def __enter__(self) -> Augmenter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- one trial ------------------------------------------------------------------------

    def trial(self, index: int, seed: int, report: AugmentReport) -> SourceDemo | None:
        """Trial `index` (randomness from (seed, AUGMENT_SALT, index)): an accepted
        trajectory in the source-demo schema, or None with the rejection in `report`."""
        t_start = time.perf_counter()
        report.trials += 1
        prm = self.params
        rng = np.random.default_rng([seed, AUGMENT_SALT, index])
        # A fresh physics world per trial: Bullet's restoreState leaves solver and contact
        # caches that differ with what ran before (1e-4 m after settling), and trial i must
        # come out the same whichever shard runs it, after whichever trials.
        self.world.close()
        self.world = world = World(self.scene)
        if not randomise_objects(world, rng, prm.min_object_gap_m):
            report.reject("randomisation", "no non-overlapping layout")
            return None
        world.step(60)
        names = world.object_names
        poses = {n: world.object_pose(n) for n in names}
        initial = np.array([[*poses[n][0], *poses[n][1]] for n in names])
        for n, pose in poses.items():
            self.checker.set_object_pose(n, *pose)

        t0 = time.perf_counter()
        plan = self._build_plan(poses, rng)
        report.add_time("build", time.perf_counter() - t0)
        for n, pose in poses.items():
            self.checker.set_object_pose(n, *pose)
        if isinstance(plan, Rejection):
            report.reject(plan.category, plan.detail)
            return None
        q_targets, gripper, operator, step = plan

        t0 = time.perf_counter()
        frames = self._execute(q_targets, gripper)
        report.add_time("execution", time.perf_counter() - t0)
        t0 = time.perf_counter()
        verdict = evaluate_rubric(self.spec.rubric, frames, self.scene)
        if not verdict.success:
            report.add_time("judge", time.perf_counter() - t0)
            report.rubric_stages[verdict.failed_stage or "?"] += 1
            report.reject("rubric", f"{verdict.failed_stage}: {verdict.reason}")
            return None
        why = check_plausibility(frames, self.scene, self.manipulated, self.v_max, prm.plausibility)
        report.add_time("judge", time.perf_counter() - t0)
        if why is not None:
            report.reject("plausibility:" + why.split(":")[0], why)
            return None
        report.accepted += 1
        report.add_time("accepted_trials", time.perf_counter() - t_start)
        return SourceDemo(
            episode=index,
            seed=[seed, AUGMENT_SALT, index],
            fps=self.fps,
            t=np.array([f.t for f in frames]),
            arm_q=np.array([f.arm_positions for f in frames]),
            arm_target=q_targets,
            gripper_command=gripper,
            gripper_opening=np.array([f.gripper_opening for f in frames]),
            ee_pose=np.array([[*f.tcp[0], *f.tcp[1]] for f in frames]),
            object_names=tuple(names),
            object_poses=np.array(
                [[[*f.objects[n][0], *f.objects[n][1]] for n in names] for f in frames]
            ),
            operator=operator,
            step=step,
            skeleton=self.skeleton,
            initial_poses=initial,
        )

    # --- internals ------------------------------------------------------------------------

    def sources_by_distance(self, s: int, poses, held_T: Array | None = None) -> list[int]:
        """Source indices ordered by how near their subtask-s reference object sat to where
        it is now (planar distance + yaw_weight_m per radian of heading for grasps) and, for
        a place with the object held as held_T (TCP-from-object), how differently the
        source held it (in_hand_weight)."""
        prm = self.params
        names = self.world.object_names
        i_ref = names.index(self.template[s].ref)
        pos, wxyz = poses[self.template[s].ref]
        dist = []
        for k, demo in enumerate(self.sources):
            sub = self.subtasks[k][s]
            src = demo.object_poses[sub.start, i_ref]
            d = float(np.linalg.norm(src[:2] - pos[:2]))
            if self.template[s].kind == "grasp":
                d += prm.yaw_weight_m * abs(_wrap(yaw_of(src[3:]) - yaw_of(wxyz)))
            elif held_T is not None:
                d += prm.in_hand_weight * _pose_difference(
                    _held_pose(demo, sub.start, names.index(sub.obj)), held_T, prm.yaw_weight_m
                )
            dist.append(d)
        return sorted(range(len(dist)), key=lambda k: (dist[k], k))

    def _carry_segment(self, demo: SourceDemo, sub: Subtask, poses, q_cur, step_limit):
        """(carry transform, joint targets per frame) for one source subtask, or a
        Rejection when IK fails or jumps."""
        world = self.world
        i_ref = world.object_names.index(sub.ref)
        src_ref = demo.object_poses[sub.start, i_ref]
        source_frame = pose_matrix(src_ref[:3], src_ref[3:])
        new_frame = symmetric_frame(
            (src_ref[:3], src_ref[3:]),
            poses[sub.ref],
            object_symmetry(self.scene, sub.ref, sub.kind),
        )
        carry = new_frame @ np.linalg.inv(source_frame)
        seg_q: list[Array] = []
        for k in range(sub.start, sub.stop):
            ee = demo.ee_pose[k]
            pos, wxyz = matrix_pose(carry @ pose_matrix(ee[:3], ee[3:]))
            # The segment's first pose is seeded from the source's own joints there (the
            # carried pose is near it); later poses from the previous solution.
            seed_q = seg_q[-1] if seg_q else demo.arm_q[k]
            ik = world.inverse_kinematics(pos, wxyz, seed=seed_q, refinements=2)
            if not ik.success and not seg_q:
                ik = world.inverse_kinematics(pos, wxyz, seed=q_cur, refinements=4)
            if not ik.success:
                return Rejection("ik", f"{sub.kind} {sub.obj}: no IK at frame {k - sub.start}")
            if seg_q and np.any(np.abs(ik.joint_positions - seg_q[-1]) > step_limit):
                return Rejection("ik_discontinuity", f"{sub.kind} {sub.obj}: joint jump")
            seg_q.append(ik.joint_positions)
        return carry, seg_q

    def _build_plan(self, poses, rng):
        """Per-frame (q targets (T, n), gripper (T,), operator (T,), step (T,)) for the
        whole trial, or a Rejection."""
        prm = self.params
        world = self.world
        names = world.object_names
        q_cur = world.get_arm()
        qs, grip, ops, steps = [q_cur], [1.0], [MOVE_FREE], [0]
        held: tuple[str, Array] | None = None  # (object, TCP-from-object)
        step_limit = prm.max_joint_step * self.v_max / self.fps
        for s in range(len(self.template)):
            # The nearest source first; the next ones when its carried segment has no IK.
            found = None
            held_T = held[1] if held is not None else None
            for k in self.sources_by_distance(s, poses, held_T)[: prm.source_tries]:
                demo, sub = self.sources[k], self.subtasks[k][s]
                found = self._carry_segment(demo, sub, poses, q_cur, step_limit)
                if not isinstance(found, Rejection):
                    break
            if isinstance(found, Rejection):
                return found
            carry, seg_q = found
            bridge = self._bridge(q_cur, seg_q[0], held, int(rng.integers(2**31)))
            if isinstance(bridge, str):
                return Rejection("bridge", f"to {sub.kind} {sub.obj}: {bridge}")
            g_now = grip[-1]
            for q in bridge[1:]:
                qs.append(q)
                grip.append(g_now)
                ops.append(MOVE_HOLDING if held else MOVE_FREE)
                steps.append(sub.step - 1)
            for j, k in enumerate(range(sub.start, sub.stop)):
                qs.append(seg_q[j])
                grip.append(float(demo.gripper_command[k]))
                ops.append(int(demo.operator[k]))
                steps.append(int(demo.step[k]))
            q_cur = seg_q[-1]
            if sub.kind == "grasp":
                # What the source held at the end of its lift, as TCP-from-object.
                held = (sub.obj, _held_pose(demo, sub.stop - 1, names.index(sub.obj)))
            else:
                # Where the object now rests (carried like the segment), for later bridges.
                placed = demo.object_poses[sub.stop - 1, names.index(sub.obj)]
                self.checker.set_object_pose(
                    sub.obj, *matrix_pose(carry @ pose_matrix(placed[:3], placed[3:]))
                )
                held = None
        for _ in range(prm.settle_frames):
            qs.append(q_cur)
            grip.append(grip[-1])
            ops.append(ops[-1])
            steps.append(steps[-1])
        return (
            np.asarray(qs),
            np.asarray(grip, dtype=np.float64),
            np.asarray(ops, dtype=np.int16),
            np.asarray(steps, dtype=np.int16),
        )

    def _bridge(self, a: Array, b: Array, held, seed: int) -> Array | str:
        """Frames (K, n) from a to b at the demo fps: the straight joint line when it is
        collision-free, else an OMPL path; time-parameterised (gentler when holding)."""
        prm = self.params
        kw = {} if held is None else {"held_object": held[0], "grasp_T": held[1]}
        if held is not None:
            support = self.scene.support.name
            kw["ignore"] = ((held[0], support),)
        path = densify(np.stack([a, b]), prm.line_step_rad)
        if held is not None:
            self.checker.set_object_pose(held[0], *matrix_pose(self.checker.tcp_pose(a) @ held[1]))
        if any(self.checker.collision_reason(q, **kw) for q in path[1:]):
            res = plan_joint_path(
                self.checker, a, b, rng_seed=seed, time_limit_s=prm.motion_time_limit_s, **kw
            )
            if not res.success:
                return f"{res.status}: {res.reason}"
            path = res.path
        fraction = prm.bridge_holding_fraction if held else prm.bridge_velocity_fraction
        accel = prm.holding_acceleration_rad_s2 if held else prm.acceleration_rad_s2
        traj = time_parameterize(
            path, self.v_max * fraction, np.full_like(self.v_max, accel), dt=1.0 / self.fps
        )
        return traj.q

    def _execute(self, q_targets: Array, gripper: Array) -> list[SimFrame]:
        """Open-loop execution at SIM_HZ: arm targets interpolated linearly between frames,
        the gripper command of each frame interval; one SimFrame per frame."""
        world = self.world
        per = SIM_HZ // self.fps
        frames = [record_frame(world, 0.0)]
        for i in range(1, len(q_targets)):
            world.set_gripper(float(gripper[i]))
            a, b = q_targets[i - 1], q_targets[i]
            for k in range(1, per + 1):
                world.command_arm(a + (b - a) * (k / per))
                world.step(1)
            frames.append(record_frame(world, i / self.fps))
        return frames


__all__ = [
    "AUGMENT_SALT",
    "AugmentParams",
    "AugmentReport",
    "Augmenter",
    "object_symmetry",
    "symmetric_frame",
]
