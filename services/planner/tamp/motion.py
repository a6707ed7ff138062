"""Joint-space motion planning between two arm configurations: a straight-line fast path,
else OMPL RRTConnect, then seeded shortcutting under a time cap, densification and a final
re-check. Radians; infeasibility is a result, never an exception."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import numpy.typing as npt

from services.planner.tamp.collision import CollisionChecker, Ignore

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class MotionResult:
    """A planned joint path. status: "straight_line", "planned", "invalid_start",
    "invalid_goal", "timeout" or "invalid_path". path: (K, n) radians from start to goal,
    consecutive waypoints at most `resolution` apart per joint, or None on failure."""

    success: bool
    status: str
    path: Array | None
    planning_s: float
    simplify_s: float
    reason: str = ""
    collision_checks: int = 0


def densify(path: Array, max_step: float) -> Array:
    """(K, n) waypoints with interpolated points so no joint moves more than max_step (rad)
    between consecutive rows; the given waypoints are kept."""
    path = np.asarray(path, dtype=np.float64)
    out = [path[:1]]
    for a, b in pairwise(path):
        steps = max(1, int(np.ceil(np.max(np.abs(b - a)) / max_step)))
        s = np.arange(1, steps + 1)[:, None] / steps
        out.append(a + s * (b - a))
    return np.concatenate(out)


def _segment_free(valid: Callable[[Array], bool], a: Array, b: Array, max_step: float) -> bool:
    """Whether every point of a -> b (ends excluded) at max_step spacing is valid, checked in
    bisection order so a blocked segment fails after few checks."""
    steps = int(np.ceil(np.max(np.abs(b - a)) / max_step))
    if steps <= 1:
        return True
    order, queue = [], [(1, steps - 1)]
    while queue:
        lo, hi = queue.pop(0)
        if lo > hi:
            continue
        mid = (lo + hi) // 2
        order.append(mid)
        queue += [(lo, mid - 1), (mid + 1, hi)]
    return all(valid(a + (i / steps) * (b - a)) for i in order)


def shortcut(
    path: Array,
    valid: Callable[[Array], bool],
    *,
    max_step: float,
    rng: np.random.Generator,
    attempts: int = 60,
    deadline: float = float("inf"),
) -> Array:
    """Shorten a valid (K, n) path: a greedy pass joining each waypoint to the farthest one it
    sees, then `attempts` random shortcuts between points on the path (deterministic for a
    seeded rng unless `deadline`, a time.perf_counter() value, cuts it short)."""
    path = np.asarray(path, dtype=np.float64)
    out, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not (
            time.perf_counter() < deadline and _segment_free(valid, path[i], path[j], max_step)
        ):
            j -= 1
        out.append(path[j])
        i = j
    path = np.array(out)
    for _ in range(attempts):
        if len(path) < 3 or time.perf_counter() >= deadline:
            break
        seg_len = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        s0, s1 = np.sort(rng.uniform(0.0, cum[-1], size=2))
        i0, i1 = np.searchsorted(cum, [s0, s1], side="right") - 1
        i1 = min(i1, len(path) - 2)
        if i1 <= i0:
            continue
        p0 = path[i0] + (s0 - cum[i0]) / max(seg_len[i0], 1e-12) * (path[i0 + 1] - path[i0])
        p1 = path[i1] + (s1 - cum[i1]) / max(seg_len[i1], 1e-12) * (path[i1 + 1] - path[i1])
        if _segment_free(valid, p0, p1, max_step):
            path = np.vstack([path[: i0 + 1], p0, p1, path[i1 + 1 :]])
    return _drop_duplicates(path)


RECHECK_FACTOR = 4


def plan_joint_path(
    checker: CollisionChecker,
    q_start: npt.ArrayLike,
    q_goal: npt.ArrayLike,
    *,
    rng_seed: int,
    time_limit_s: float = 1.0,
    simplify_time_s: float = 0.05,
    resolution: float = 0.02,
    held_object: str | None = None,
    grasp_T: Array | None = None,
    ignore: Ignore = (),
    clearance_m: float = 0.0,
) -> MotionResult:
    """A collision-free joint path q_start -> q_goal (radians) for checker's arm.

    resolution: the largest per-joint step (rad) between checked configurations, for the
    planner's motion checks, the shortcuts and the returned path, which is re-checked
    RECHECK_FACTOR times finer before it is returned. rng_seed seeds
    OMPL and the shortcutting. held_object / grasp_T / ignore / clearance_m: as
    CollisionChecker.collision_reason.
    """
    t0 = time.perf_counter()
    calls0 = checker.calls
    q_start = np.asarray(q_start, dtype=np.float64)
    q_goal = np.asarray(q_goal, dtype=np.float64)
    n = len(checker.robot.arm_joints)
    if q_start.shape != (n,) or q_goal.shape != (n,):
        raise ValueError(f"q_start and q_goal need shape ({n},)")
    kwargs = {
        "held_object": held_object,
        "grasp_T": grasp_T,
        "ignore": tuple(ignore),
        "clearance_m": clearance_m,
    }

    def valid(q: Array) -> bool:
        return checker.is_valid(q, **kwargs)

    def fail(status: str, reason: str, simplify_s: float = 0.0) -> MotionResult:
        return MotionResult(
            False,
            status,
            None,
            time.perf_counter() - t0,
            simplify_s,
            reason,
            checker.calls - calls0,
        )

    for label, status, q in (("start", "invalid_start", q_start), ("goal", "invalid_goal", q_goal)):
        why = checker.collision_reason(q, **kwargs)
        if why is not None:
            return fail(status, f"{label} in collision: {why}")

    def first_contact(waypoints: Array) -> str | None:
        """Re-checks a path RECHECK_FACTOR times finer than the planner checked it: thin
        obstacles (a 1 cm wall) can sit between the planner's samples."""
        fine = densify(waypoints, resolution / RECHECK_FACTOR)
        return next((w for q in fine if (w := checker.collision_reason(q, **kwargs))), None)

    straight = np.stack([q_start, q_goal])
    if _segment_free(valid, q_start, q_goal, resolution) and first_contact(straight) is None:
        path = densify(straight, resolution)
        return MotionResult(
            True, "straight_line", path, time.perf_counter() - t0, 0.0, "", checker.calls - calls0
        )

    # A path re-checked at other points than the planner's can meet a thin contact: then
    # plan again with the next seed (still deterministic), within the time limit.
    simplify_s, why = 0.0, ""
    for attempt in range(3):
        remaining = time_limit_s - (time.perf_counter() - t0)
        if remaining <= 0:
            break
        seed = rng_seed + attempt
        waypoints = _rrt_connect(checker, valid, q_start, q_goal, seed, remaining, resolution)
        if waypoints is None:
            return fail("timeout", f"no path found within {time_limit_s:g} s", simplify_s)
        t1 = time.perf_counter()
        waypoints = shortcut(
            waypoints,
            valid,
            max_step=resolution,
            rng=np.random.default_rng(seed),
            deadline=t1 + simplify_time_s,
        )
        simplify_s += time.perf_counter() - t1
        path = densify(waypoints, resolution)
        why = first_contact(waypoints)
        if why is None:
            return MotionResult(
                True,
                "planned",
                path,
                time.perf_counter() - t0 - simplify_s,
                simplify_s,
                "",
                checker.calls - calls0,
            )
    return fail("invalid_path", f"re-check failed: {why}", simplify_s)


def _rrt_connect(
    checker: CollisionChecker,
    valid: Callable[[Array], bool],
    q_start: Array,
    q_goal: Array,
    seed: int,
    time_limit_s: float,
    resolution: float,
) -> Array | None:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    n = len(q_start)
    # OMPL logs an error when the seed is set after its first RNG, yet seeding still makes
    # the next planner's samples reproducible (measured with OMPL 2.0.1).
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
    ou.setLogLevel(ou.LogLevel.LOG_WARN)

    space = ob.RealVectorStateSpace(n)
    bounds = ob.RealVectorBounds(n)
    for i, (lo, hi) in enumerate(checker.joint_limits):
        bounds.setLow(i, float(lo))
        bounds.setHigh(i, float(hi))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    setup.setStateValidityChecker(lambda s: valid(np.array([s[i] for i in range(n)])))
    info = setup.getSpaceInformation()
    # OMPL's resolution is a fraction of the space's extent in its (L2) metric; an L2 step of
    # `resolution` bounds every joint's step by it.
    info.setStateValidityCheckingResolution(resolution / space.getMaximumExtent())
    start, goal = space.allocState(), space.allocState()
    for i in range(n):
        start[i] = float(q_start[i])
        goal[i] = float(q_goal[i])
    setup.setStartAndGoalStates(start, goal)
    setup.setPlanner(og.RRTConnect(info))
    solved = setup.solve(time_limit_s)
    if not setup.haveExactSolutionPath() or not bool(solved):
        return None
    path = setup.getSolutionPath()
    return np.array([[path.getState(k)[i] for i in range(n)] for k in range(path.getStateCount())])


def _drop_duplicates(path: Array) -> Array:
    keep = np.concatenate([[True], np.any(np.abs(np.diff(path, axis=0)) > 1e-12, axis=1)])
    return path[keep]


__all__ = ["MotionResult", "densify", "plan_joint_path", "shortcut"]
