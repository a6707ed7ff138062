"""Refining a particle candidate into executable segments: the approach, lift, carry-height
and retreat configurations around each Pick / Place configuration (IK seeded from the
particle), exact pybullet validity checks, OMPL paths for the free and holding moves,
straight joint lines for approach / lift / lower / retreat, and time parameterisation.
Robot base frame, meters, radians."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.core.geometry import pose_matrix
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.execute import Segment
from services.planner.tamp.motion import densify, plan_joint_path
from services.planner.tamp.particles import Candidate, Manipulation, matrix_pose
from services.planner.tamp.timing import Trajectory, time_parameterize

Array = npt.NDArray[np.float64]


# Fractions of the nominal approach / lift / hover / retreat offsets tried in turn.
AUX_OFFSET_FRACTIONS = (1.0, 0.7, 0.5)


@dataclass(frozen=True)
class MotionParams:
    """Offsets (meters) of the auxiliary poses, speed as fractions of the robot's joint
    velocity limits, joint acceleration (rad/s^2), OMPL budgets, and how far a carried
    object stays from the other objects while it is carried (holding_clearance_m: its pose
    in the hand shifts a little under the lift's acceleration)."""

    approach_m: float = 0.10
    lift_m: float = 0.10
    hover_m: float = 0.08
    retreat_m: float = 0.08
    velocity_fraction: float = 0.7
    holding_velocity_fraction: float = 0.4
    acceleration_rad_s2: float = 3.0
    holding_acceleration_rad_s2: float = 1.5
    time_limit_s: float = 1.0
    holding_clearance_m: float = 0.01
    line_step_rad: float = 0.02
    aux_position_tolerance_m: float = 0.005
    return_home: bool = True

    def __post_init__(self) -> None:
        if min(self.approach_m, self.lift_m, self.hover_m, self.retreat_m) < 0:
            raise ValueError("offsets must be >= 0")
        if not (0 < self.velocity_fraction <= 1 and 0 < self.holding_velocity_fraction <= 1):
            raise ValueError("velocity fractions must be in (0, 1]")


@dataclass(frozen=True)
class RefineResult:
    """refine_candidate's outcome: segments on success, else `failure` (a category such as
    "ik", "collision", "motion") and `reason`. segment_planning_s: OMPL time of each
    planned segment; timings: seconds in ik, checks, motion, timing."""

    success: bool
    segments: tuple[Segment, ...] = ()
    failure: str = ""
    reason: str = ""
    segment_planning_s: tuple[float, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)


def _offset(T: Array, world_dz: float = 0.0, along_approach: float = 0.0) -> Array:
    out = T.copy()
    out[:3, 3] += T[:3, 2] * along_approach
    out[2, 3] += world_dz
    return out


def refine_candidate(
    world: World,
    checker: CollisionChecker,
    manipulations: Sequence[Manipulation],
    candidate: Candidate,
    *,
    params: MotionParams,
    rng_seed: int,
    home_step: int,
) -> RefineResult:
    """Segments for `candidate` from the world's current arm and object poses (the checker
    mirrors them and is restored before returning). home_step: the step index the final
    homing MoveFree is labelled with."""
    robot = world.robot
    v_max = np.asarray(robot.joint_velocity_limits, dtype=np.float64)
    a_max = np.full_like(v_max, params.acceleration_rad_s2)
    a_hold = np.full_like(v_max, params.holding_acceleration_rad_s2)
    support = world.scene.support.name
    saved = {name: checker.object_pose(name) for name in world.object_names}
    timings = {"ik": 0.0, "checks": 0.0, "motion": 0.0, "timing": 0.0}
    planned: list[float] = []
    segments: list[Segment] = []
    q_now = world.get_arm()

    def fail(kind: str, reason: str) -> RefineResult:
        for name, pose in saved.items():
            checker.set_object_pose(name, *pose)
        return RefineResult(False, (), kind, reason, tuple(planned), timings)

    def ik(T: Array, seed: Array, what: str) -> Array | str:
        t0 = time.perf_counter()
        pos, wxyz = matrix_pose(T)
        # Auxiliary poses (approach, lift, hover, retreat) need no millimetre accuracy.
        res = world.inverse_kinematics(
            pos, wxyz, seed=seed, position_tolerance_m=params.aux_position_tolerance_m
        )
        timings["ik"] += time.perf_counter() - t0
        if not res.success:
            return f"no IK for {what} (error {res.position_error_m:.4f} m)"
        return res.joint_positions

    def line_ok(a: Array, b: Array, what: str, **kw) -> str | None:
        t0 = time.perf_counter()
        try:
            for q in densify(np.stack([a, b]), params.line_step_rad):
                why = checker.collision_reason(q, **kw)
                if why is not None:
                    return f"{what}: {why}"
            return None
        finally:
            timings["checks"] += time.perf_counter() - t0

    def timed(path: Array, holding: bool) -> Trajectory:
        t0 = time.perf_counter()
        # A held object slips under hard accelerations: carrying moves are gentler.
        fraction = params.holding_velocity_fraction if holding else params.velocity_fraction
        out = time_parameterize(
            path, v_max * fraction, a_hold if holding else a_max, dt=world.time_step_s
        )
        timings["timing"] += time.perf_counter() - t0
        return out

    def plan(a: Array, b: Array, what: str, seed: int, **kw):
        t0 = time.perf_counter()
        res = plan_joint_path(checker, a, b, rng_seed=seed, time_limit_s=params.time_limit_s, **kw)
        timings["motion"] += time.perf_counter() - t0
        planned.append(res.planning_s + res.simplify_s)
        if not res.success:
            return f"{what}: {res.status}: {res.reason}"
        return res.path

    def line(a: Array, b: Array) -> Array:
        return densify(np.stack([a, b]), params.line_step_rad)

    fast, slow = False, True  # timed(..., holding)
    for i, (m, choice) in enumerate(zip(manipulations, candidate.choices, strict=True)):
        obj = m.obj
        world_obj = pose_matrix(*checker.object_pose(obj))
        T_grasp = world_obj @ choice.obj_from_tcp
        T_place = pose_matrix(*choice.placement) @ choice.obj_from_tcp
        grasp_T = np.linalg.inv(choice.obj_from_tcp)  # TCP-from-object
        q_pick, q_place = choice.q_pick, choice.q_place
        # name: (base pose, offset along the approach axis, world-z offset, IK seed)
        aux = {
            "pre-grasp": (T_grasp, -params.approach_m, 0.0, q_pick),
            "lift": (T_grasp, 0.0, params.lift_m, q_pick),
            "above placement": (T_place, 0.0, params.hover_m, q_place),
            "retreat": (T_place, 0.0, params.retreat_m, q_place),
        }
        q: dict[str, Array] = {}
        for name, (base, along, dz, seed) in aux.items():
            # Near the edge of the workspace the full offset can be out of reach: shorter
            # approach / lift distances still give a clean motion.
            for f in AUX_OFFSET_FRACTIONS:
                pose = _offset(base, world_dz=f * dz, along_approach=f * along)
                out = ik(pose, seed, f"{name} of {obj}")
                if not isinstance(out, str):
                    break
            if isinstance(out, str):
                return fail("ik", out)
            q[name] = out
        touch = (("robot", obj),)
        held = {"held_object": obj, "grasp_T": grasp_T}
        t0 = time.perf_counter()
        why = (
            checker.collision_reason(q["pre-grasp"])
            # The open hand reaches its grasp without touching the object: a finger that
            # brushes it on the way in pushes it out of the grasp.
            or checker.collision_reason(q_pick)
            or checker.closing_reason(q_pick, obj)
            or checker.collision_reason(q_place, ignore=((obj, m.target),), **held)
        )
        timings["checks"] += time.perf_counter() - t0
        if why:
            return fail("collision", f"{obj}: {why}")
        for problem in (
            line_ok(q["pre-grasp"], q_pick, f"approach {obj}"),
            line_ok(q_pick, q["lift"], f"lift {obj}", ignore=((obj, support),), **held),
        ):
            if problem:
                return fail("collision", problem)
        step_free = m.pick_step - 1
        path = plan(q_now, q["pre-grasp"], f"MoveFree to {obj}", rng_seed + 10 * i)
        if isinstance(path, str):
            return fail("motion", path)
        segments.append(Segment("MoveFree", timed(path, fast), 1.0, None, obj, step_free))
        segments.append(
            Segment("Pick", timed(line(q["pre-grasp"], q_pick), fast), 1.0, True, obj, m.pick_step)
        )
        segments.append(
            Segment("Pick", timed(line(q_pick, q["lift"]), slow), 0.0, None, obj, m.pick_step)
        )
        # Carry from the lifted pose: the object travels with the hand.
        checker.set_object_pose(obj, *matrix_pose(checker.tcp_pose(q["lift"]) @ grasp_T))
        path = plan(
            q["lift"],
            q["above placement"],
            f"MoveHolding {obj}",
            rng_seed + 10 * i + 1,
            clearance_m=params.holding_clearance_m,
            **held,
        )
        if isinstance(path, str):
            return fail("motion", path)
        problem = line_ok(
            q["above placement"], q_place, f"lower {obj}", ignore=((obj, m.target),), **held
        )
        if problem:
            return fail("collision", problem)
        checker.set_object_pose(obj, *choice.placement)
        problem = line_ok(q_place, q["retreat"], f"retreat from {obj}", ignore=touch)
        if problem:
            return fail("collision", problem)
        segments.append(Segment("MoveHolding", timed(path, slow), 0.0, None, obj, m.place_step - 1))
        segments.append(
            Segment(
                "Place",
                timed(line(q["above placement"], q_place), slow),
                0.0,
                False,
                obj,
                m.place_step,
            )
        )
        segments.append(
            Segment("Place", timed(line(q_place, q["retreat"]), fast), 1.0, None, obj, m.place_step)
        )
        q_now = q["retreat"]
    if params.return_home:
        home = np.asarray(robot.home, dtype=np.float64)
        path = plan(q_now, home, "MoveFree home", rng_seed + 999)
        if isinstance(path, str):
            return fail("motion", path)
        segments.append(Segment("MoveFree", timed(path, fast), 1.0, None, None, home_step))
    for name, pose in saved.items():
        checker.set_object_pose(name, *pose)
    return RefineResult(True, tuple(segments), "", "", tuple(planned), timings)


__all__ = ["MotionParams", "RefineResult", "refine_candidate"]
