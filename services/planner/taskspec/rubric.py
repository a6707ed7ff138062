"""The staged success rubric: thirteen predefined checkers with typed arguments, stages that
each name one (with optional failure conditions and a deadline), compilation and validation
against a scene, a default rubric for On/In goals, and evaluation over recorded frames."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError, check_atom
from services.planner.taskspec.recording import SimFrame, view_of
from services.planner.taskspec.vocabulary import (
    VOCABULARY,
    Tolerances,
    WorldView,
    describe_kinds,
    has_arg_type,
    object_types,
)
from services.robots import get_robot

ParamKind = Literal[
    "movable",
    "surface",
    "container",
    "support",
    "any",
    "length_m",
    "angle_deg",
    "angle_rad",
    "speed_mps",
    "region",
]
OBJECT_KINDS = ("movable", "surface", "container", "support", "any")
Region = tuple[tuple[float, float], tuple[float, float]]  # ((x_lo, x_hi), (y_lo, y_hi)), m


@dataclass(frozen=True)
class Param:
    """One typed checker argument. Object kinds name a scene body of that ArgType; length_m
    (meters, >= 0), angle_deg (degrees, 0..180), angle_rad (radians, >= 0), speed_mps (m/s,
    >= 0) are numbers; region is {"x": [lo, hi], "y": [lo, hi]} in meters (robot base frame)."""

    name: str
    kind: ParamKind


@dataclass(frozen=True)
class CheckContext:
    """What a checker sees at one frame: the frame and its view, the rollout's first frame
    (the reference for lifts and disturbances), the previous frame, tolerances, the arm's
    home (radians) and the objects the rubric manipulates."""

    scene: SceneDescription
    frame: SimFrame
    view: WorldView
    first: SimFrame
    first_view: WorldView
    previous: SimFrame | None
    tolerances: Tolerances
    home: tuple[float, ...] | None
    manipulated: frozenset[str]


@dataclass(frozen=True)
class Checker:
    """A predefined success checker: name, typed parameters, what it tests, the test, and
    whether its first argument is an object the task moves (exempt from disturbance)."""

    name: str
    params: tuple[Param, ...]
    description: str
    check: Callable[[CheckContext, tuple[Any, ...]], bool] = field(repr=False)
    moves_first_arg: bool = True

    def signature(self) -> str:
        return f"{self.name}({', '.join(f'{p.name}: {p.kind}' for p in self.params)})"


# --- the thirteen checkers ------------------------------------------------------------------


def _gripper_near(ctx: CheckContext, args) -> bool:
    obj, dist = args
    tcp = ctx.view.tcp_position
    return tcp is not None and float(np.linalg.norm(tcp - ctx.view.bodies[obj].position)) <= dist


def _grasped(ctx: CheckContext, args) -> bool:
    return ctx.view.grasped(args[0])


def _lifted(ctx: CheckContext, args) -> bool:
    obj, height = args
    return ctx.frame.objects[obj][0][2] - ctx.first.objects[obj][0][2] >= height


def _above(ctx: CheckContext, args) -> bool:
    obj, target, clearance = args
    view, tol = ctx.view, ctx.tolerances
    lo, hi = view.bodies[target].aabb()
    allowed = np.maximum((hi[:2] - lo[:2]) / 2 - tol.footprint_margin_m, tol.xy_tolerance_m)
    offset = np.abs(view.bodies[obj].position[:2] - (lo[:2] + hi[:2]) / 2)
    return bool(np.all(offset <= allowed)) and view.bottom(obj) >= view.top(target) + clearance


def _on(ctx: CheckContext, args) -> bool:
    return VOCABULARY["On"].evaluate(ctx.view, tuple(args), ctx.tolerances)


def _inside(ctx: CheckContext, args) -> bool:
    return VOCABULARY["In"].evaluate(ctx.view, tuple(args), ctx.tolerances)


def _upright(ctx: CheckContext, args) -> bool:
    obj, angle = args
    return ctx.view.bodies[obj].tilt_deg() <= angle


def _released(ctx: CheckContext, args) -> bool:
    obj = args[0]
    return not ctx.view.grasped(obj) and not ctx.frame.touching("robot", obj)


def _speed(ctx: CheckContext, obj: str) -> float:
    velocity = ctx.frame.object_velocities.get(obj)
    if velocity is not None:
        return float(np.linalg.norm(velocity[0]))
    prev = ctx.previous
    if prev is None or ctx.frame.t <= prev.t:
        return 0.0
    moved = np.subtract(ctx.frame.objects[obj][0], prev.objects[obj][0])
    return float(np.linalg.norm(moved)) / (ctx.frame.t - prev.t)


def _settled(ctx: CheckContext, args) -> bool:
    obj, speed = args
    return _speed(ctx, obj) <= speed


def _static_objects_undisturbed(ctx: CheckContext, args) -> bool:
    (tolerance,) = args
    for name, (position, _) in ctx.frame.objects.items():
        if name in ctx.manipulated:
            continue
        start = ctx.first.objects[name][0]
        if float(np.linalg.norm(np.subtract(position, start))) > tolerance:
            return False
    return True


def _no_collision_with(ctx: CheckContext, args) -> bool:
    return not ctx.frame.touching("robot", args[0])


def _at_home(ctx: CheckContext, args) -> bool:
    (tolerance,) = args
    if ctx.home is None:
        return False
    q = ctx.frame.arm_positions or ctx.frame.joint_positions[: len(ctx.home)]
    if len(q) != len(ctx.home):
        return False
    return float(np.max(np.abs(np.subtract(q, ctx.home)))) <= tolerance


def _pushed_into_region(ctx: CheckContext, args) -> bool:
    obj, ((x_lo, x_hi), (y_lo, y_hi)) = args
    x, y, _ = ctx.frame.objects[obj][0]
    if not (x_lo <= x <= x_hi and y_lo <= y <= y_hi):
        return False
    # Pushed, not carried: its bottom is still at its starting height.
    drop = abs(ctx.view.bottom(obj) - ctx.first_view.bottom(obj))
    return drop <= ctx.tolerances.z_tolerance_m


def _p(name: str, kind: ParamKind) -> Param:
    return Param(name, kind)


_CHECKERS = [
    Checker(
        "gripper_near",
        (_p("obj", "any"), _p("dist", "length_m")),
        "the TCP is within dist meters of obj's centre",
        _gripper_near,
    ),
    Checker(
        "grasped",
        (_p("obj", "movable"),),
        "obj is pinched between the fingers (or attached to the hand)",
        _grasped,
    ),
    Checker(
        "lifted",
        (_p("obj", "movable"), _p("height", "length_m")),
        "obj's centre is at least height meters above where it was in the first frame",
        _lifted,
    ),
    Checker(
        "above",
        (_p("obj", "movable"), _p("target", "any"), _p("clearance", "length_m")),
        "obj's centre is over target's top footprint and its bottom at least clearance "
        "meters above target's top",
        _above,
    ),
    Checker(
        "on",
        (_p("obj", "movable"), _p("surface", "support")),
        "On(obj, surface) holds (vocabulary predicate)",
        _on,
    ),
    Checker(
        "inside",
        (_p("obj", "movable"), _p("container", "container")),
        "In(obj, container) holds (vocabulary predicate)",
        _inside,
    ),
    Checker(
        "upright",
        (_p("obj", "any"), _p("angle", "angle_deg")),
        "obj's z axis is within angle degrees of vertical",
        _upright,
    ),
    Checker(
        "released",
        (_p("obj", "movable"),),
        "obj is neither grasped nor touched by the robot",
        _released,
    ),
    Checker(
        "settled",
        (_p("obj", "movable"), _p("speed", "speed_mps")),
        "obj's linear speed is at most speed m/s",
        _settled,
    ),
    Checker(
        "static_objects_undisturbed",
        (_p("tolerance", "length_m"),),
        "every object the rubric does not manipulate is within tolerance meters of where it "
        "was in the first frame",
        _static_objects_undisturbed,
        moves_first_arg=False,
    ),
    Checker(
        "no_collision_with",
        (_p("obj", "any"),),
        "the robot does not touch obj (an object or the support)",
        _no_collision_with,
        moves_first_arg=False,
    ),
    Checker(
        "at_home",
        (_p("tolerance", "angle_rad"),),
        "every arm joint is within tolerance radians of the robot's home",
        _at_home,
        moves_first_arg=False,
    ),
    Checker(
        "pushed_into_region",
        (_p("obj", "movable"), _p("region", "region")),
        "obj's centre is inside region (x, y ranges, meters) with its bottom still at its "
        "starting height (pushed, not carried)",
        _pushed_into_region,
    ),
]
CHECKERS: dict[str, Checker] = {c.name: c for c in _CHECKERS}
assert len(CHECKERS) == 13, "the paper fixes thirteen checkers"


# --- rubric data ----------------------------------------------------------------------------


def _format_arg(value: Any) -> str:
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[0], tuple):
        (x_lo, x_hi), (y_lo, y_hi) = value
        return f"x[{x_lo:g}, {x_hi:g}] y[{y_lo:g}, {y_hi:g}]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _arg_to_json(value: Any) -> Any:
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[0], tuple):
        return {"x": list(value[0]), "y": list(value[1])}
    return value


@dataclass(frozen=True)
class CheckerCall:
    """One checker applied to arguments; as a failure condition it fires when the checker
    holds, or when it does not if `negated` ("not static_objects_undisturbed(0.03)")."""

    checker: str
    args: tuple[Any, ...] = ()
    negated: bool = False

    def __str__(self) -> str:
        call = f"{self.checker}({', '.join(_format_arg(a) for a in self.args)})"
        return f"not {call}" if self.negated else call

    def to_json(self) -> dict:
        return {
            "checker": self.checker,
            "args": [_arg_to_json(a) for a in self.args],
            "negated": self.negated,
        }


@dataclass(frozen=True)
class RubricStage:
    """A stage: satisfied at the first frame (after the previous stage's) where
    checker(*args) holds. fail_if: conditions that abort the rollout while this stage is
    pending. within_s: seconds after the previous stage (or the first frame) by which it
    must be satisfied. must_hold_at_end: its checker must also hold on the last frame (the
    last stage's always must)."""

    name: str
    checker: str
    args: tuple[Any, ...] = ()
    fail_if: tuple[CheckerCall, ...] = ()
    within_s: float | None = None
    must_hold_at_end: bool = False

    @property
    def call(self) -> CheckerCall:
        return CheckerCall(self.checker, self.args)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "checker": self.checker,
            "args": [_arg_to_json(a) for a in self.args],
            "fail_if": [c.to_json() for c in self.fail_if],
            "within_s": self.within_s,
            "must_hold_at_end": self.must_hold_at_end,
        }


@dataclass(frozen=True)
class Rubric:
    """An ordered sequence of stages; success when all are satisfied in order, no failure
    condition fires, and the terminal stages still hold on the last frame."""

    stages: tuple[RubricStage, ...]

    def to_json(self) -> dict:
        """{"stages": [{name, checker, args, fail_if, within_s, must_hold_at_end}, ...]}."""
        return {"stages": [s.to_json() for s in self.stages]}

    @staticmethod
    def from_json(data: Any) -> Rubric:
        """Parse to_json() output (or a bare list of stages), validating structure, checker
        names, arity and argument types; object names are not checked (compile_rubric
        checks them against a scene). Raises TaskSpecError with paths like rubric[2].args[0]."""
        return _parse_rubric(data, None)

    def manipulated(self) -> frozenset[str]:
        """Objects the rubric moves: first arguments of checkers that move them."""
        calls = [s.call for s in self.stages] + [c for s in self.stages for c in s.fail_if]
        return frozenset(c.args[0] for c in calls if CHECKERS[c.checker].moves_first_arg and c.args)


@dataclass(frozen=True)
class RubricResult:
    """The verdict: success, how many stages passed, the failing stage's name and why (None
    and a summary on success), the frame where it was decided, and the frame index at
    which each passed stage was satisfied."""

    success: bool
    stages_passed: int
    failed_stage: str | None
    reason: str
    frame_index: int
    stage_frames: tuple[int, ...] = ()


# --- compilation ----------------------------------------------------------------------------


class _Errors:
    def __init__(self) -> None:
        self.items: list[dict] = []

    def add(self, path: str, message: str) -> None:
        self.items.append({"path": path, "message": message})

    def raise_if_any(self) -> None:
        if self.items:
            first = self.items[0]
            more = f" (and {len(self.items) - 1} more)" if len(self.items) > 1 else ""
            raise TaskSpecError(
                f"invalid rubric: {first['path']}: {first['message']}{more}", errors=self.items
            )


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _parse_region(value: Any) -> Region | None:
    if isinstance(value, Mapping) and set(value) == {"x", "y"}:
        ranges = [value["x"], value["y"]]
    elif isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 4:
        ranges = [value[:2], value[2:]]
    else:
        return None
    out = []
    for rng in ranges:
        if not isinstance(rng, Sequence) or isinstance(rng, str) or len(rng) != 2:
            return None
        lo, hi = _number(rng[0]), _number(rng[1])
        if lo is None or hi is None or lo > hi:
            return None
        out.append((lo, hi))
    return (out[0], out[1])


def _parse_arg(value: Any, param: Param, types, path: str, errors: _Errors) -> Any:
    kind = param.kind
    if kind in OBJECT_KINDS:
        if not isinstance(value, str):
            errors.add(path, f"{param.name} must be an object name, got {value!r}")
            return value
        if types is not None:
            if value not in types:
                errors.add(path, f"unknown object {value!r}; known: {', '.join(types)}")
            elif not has_arg_type(types[value], kind):
                have = describe_kinds(types[value])
                errors.add(path, f"{param.name} must be {kind}; {value!r} is {have}")
        return value
    if kind == "region":
        region = _parse_region(value)
        if region is None:
            errors.add(path, f"{param.name} must be {{'x': [lo, hi], 'y': [lo, hi]}} (meters)")
        return region
    number = _number(value)
    if number is None or number < 0:
        errors.add(path, f"{param.name} must be a finite number >= 0 ({kind}), got {value!r}")
        return value
    if kind == "angle_deg" and number > 180:
        errors.add(path, f"{param.name} must be at most 180 degrees, got {number:g}")
    return number


def _parse_call(data: Any, types, path: str, errors: _Errors, *, allow_negated: bool):
    """(checker, args, negated) of a {checker, args[, negated]} mapping, or None."""
    if not isinstance(data, Mapping):
        errors.add(path, "must be an object with checker and args")
        return None
    allowed = {"checker", "args"} | ({"negated"} if allow_negated else set())
    for key in data:
        if key not in allowed and not (not allow_negated and key in _STAGE_KEYS):
            errors.add(f"{path}.{key}", "unknown field")
    name = data.get("checker")
    checker = CHECKERS.get(name) if isinstance(name, str) else None
    if checker is None:
        errors.add(f"{path}.checker", f"unknown checker {name!r}; known: {', '.join(CHECKERS)}")
        return None
    raw = data.get("args", [])
    params = checker.params
    if isinstance(raw, Mapping):
        unknown = [k for k in raw if k not in {p.name for p in params}]
        for key in unknown:
            errors.add(f"{path}.args.{key}", f"{checker.signature()} has no argument {key!r}")
        missing = [p.name for p in params if p.name not in raw]
        if missing:
            errors.add(f"{path}.args", f"{checker.signature()} needs {', '.join(missing)}")
            return None
        raw = [raw[p.name] for p in params]
    elif not isinstance(raw, Sequence) or isinstance(raw, str):
        errors.add(f"{path}.args", "must be a list (or an object keyed by argument name)")
        return None
    if len(raw) != len(params):
        errors.add(
            f"{path}.args",
            f"{checker.signature()} takes {len(params)} argument(s), got {len(raw)}",
        )
        return None
    args = tuple(
        _parse_arg(v, p, types, f"{path}.args[{i}]", errors)
        for i, (v, p) in enumerate(zip(raw, params, strict=True))
    )
    negated = data.get("negated", False)
    if not isinstance(negated, bool):
        errors.add(f"{path}.negated", "must be true or false")
        negated = False
    return checker.name, args, negated


_STAGE_KEYS = {"name", "checker", "args", "fail_if", "within_s", "must_hold_at_end"}


def _parse_rubric(data: Any, scene: SceneDescription | None) -> Rubric:
    errors = _Errors()
    if isinstance(data, Mapping):
        extra = [k for k in data if k != "stages"]
        for key in extra:
            errors.add(f"rubric.{key}", "unknown field")
        data = data.get("stages")
    if not isinstance(data, Sequence) or isinstance(data, str) or not data:
        errors.add("rubric", "must be a non-empty list of stages")
        errors.raise_if_any()
    types = object_types(scene) if scene is not None else None
    stages, names = [], set()
    for i, raw in enumerate(data):
        path = f"rubric[{i}]"
        if not isinstance(raw, Mapping):
            errors.add(path, "a stage must be an object with name, checker and args")
            continue
        name = raw.get("name")
        if not isinstance(name, str) or not name.strip():
            errors.add(f"{path}.name", "must be a non-empty string")
        elif name in names:
            errors.add(f"{path}.name", f"duplicate stage name {name!r}")
        names.add(name)
        call = _parse_call(raw, types, path, errors, allow_negated=False)
        fail_if = []
        raw_fail = raw.get("fail_if", [])
        if not isinstance(raw_fail, Sequence) or isinstance(raw_fail, str):
            errors.add(f"{path}.fail_if", "must be a list of checker calls")
            raw_fail = []
        for j, item in enumerate(raw_fail):
            parsed = _parse_call(item, types, f"{path}.fail_if[{j}]", errors, allow_negated=True)
            if parsed is not None:
                fail_if.append(CheckerCall(*parsed))
        within = raw.get("within_s")
        if within is not None and ((_number(within) is None) or within <= 0):
            errors.add(f"{path}.within_s", f"must be a number of seconds > 0, got {within!r}")
        final = raw.get("must_hold_at_end", False)
        if not isinstance(final, bool):
            errors.add(f"{path}.must_hold_at_end", "must be true or false")
        if call is not None and isinstance(name, str):
            stages.append(
                RubricStage(
                    name=name,
                    checker=call[0],
                    args=call[1],
                    fail_if=tuple(fail_if),
                    within_s=None if within is None else _number(within),
                    must_hold_at_end=final is True,
                )
            )
    errors.raise_if_any()
    return Rubric(tuple(stages))


def compile_rubric(data: Any, scene: SceneDescription) -> Rubric:
    """Validate a rubric (to_json() form, or a bare list of stages) against `scene`: known
    checkers, arity, argument types, object names that exist with the declared ArgType.
    Fails closed: TaskSpecError listing every problem with a path like rubric[2].args[0]."""
    return _parse_rubric(data, scene)


# --- the default rubric ---------------------------------------------------------------------


def default_rubric(
    goals: Sequence[Atom],
    scene: SceneDescription,
    *,
    reach_m: float = 0.05,
    lift_m: float = 0.03,
    clearance_m: float = 0.01,
    undisturbed_m: float = 0.03,
    settle_mps: float = 0.02,
) -> Rubric:
    """Pick-and-place stages for each On(x, y) / In(x, y) goal in order: reach (TCP within
    reach_m), grasp, lift (lift_m), transport (above y by clearance_m, failing if x leaves the
    hand), place (on/inside, must still hold at the end), release; then settle (x slower
    than settle_mps) for each object. Every stage fails when an object the rubric does not
    move shifts more than undisturbed_m. Holding(x) gives reach, grasp, lift (held to the
    end); Upright(x) a final upright stage. Stage names are reach, grasp, ... for one object
    and reach:x, grasp:x, ... for several. Raises TaskSpecError for other goals."""
    for i, goal in enumerate(goals):
        check_atom(goal, scene, path=f"goals[{i}]")
        if goal.predicate not in ("On", "In", "Holding", "Upright"):
            raise TaskSpecError.at(f"goals[{i}]", f"no default rubric stages for {goal}")
    if not goals:
        raise TaskSpecError.at("goals", "at least one goal is needed")
    staged: dict[str, int] = {}
    for i, goal in enumerate(goals):
        if goal.predicate in ("On", "In", "Holding"):
            if goal.args[0] in staged:
                first = staged[goal.args[0]]
                message = f"{goal} moves {goal.args[0]} again (goals[{first}] already does)"
                raise TaskSpecError.at(f"goals[{i}]", message)
            staged[goal.args[0]] = i
    moved = list(dict.fromkeys(g.args[0] for g in goals if g.predicate != "Upright"))
    undisturbed = CheckerCall("static_objects_undisturbed", (undisturbed_m,), negated=True)

    def name(stage: str, obj: str) -> str:
        return stage if len(moved) <= 1 else f"{stage}:{obj}"

    stages: list[RubricStage] = []

    def add(stage: str, obj: str, checker: str, args: tuple, *, held=False, final=False):
        fail_if = (
            (undisturbed, CheckerCall("grasped", (obj,), negated=True)) if held else (undisturbed,)
        )
        stages.append(RubricStage(name(stage, obj), checker, args, fail_if, None, final))

    for goal in goals:
        if goal.predicate == "Upright":
            continue
        x = goal.args[0]
        add("reach", x, "gripper_near", (x, reach_m))
        add("grasp", x, "grasped", (x,))
        if goal.predicate == "Holding":
            add("lift", x, "lifted", (x, lift_m), held=True, final=True)
            continue
        y = goal.args[1]
        add("lift", x, "lifted", (x, lift_m), held=True)
        add("transport", x, "above", (x, y, clearance_m), held=True)
        add("place", x, "inside" if goal.predicate == "In" else "on", (x, y), final=True)
        add("release", x, "released", (x,))
    for x in moved:
        if any(g.predicate != "Holding" and g.args[0] == x for g in goals):
            add("settle", x, "settled", (x, settle_mps))
    for goal in goals:
        if goal.predicate == "Upright":
            x = goal.args[0]
            angle = Tolerances().upright_angle_deg
            stages.append(
                RubricStage(name("upright", x), "upright", (x, angle), (undisturbed,), None, True)
            )
    return Rubric(tuple(stages))


# --- evaluation -----------------------------------------------------------------------------


def _holds(call: CheckerCall, ctx: CheckContext) -> bool:
    return CHECKERS[call.checker].check(ctx, tuple(call.args))


def evaluate_rubric(
    rubric: Rubric,
    frames: Sequence[SimFrame],
    scene: SceneDescription,
    *,
    tolerances: Tolerances | None = None,
    home: Sequence[float] | None = None,
) -> RubricResult:
    """Judge a rollout. Stages must be satisfied in order over time (several may pass on one
    frame); while a stage is pending its failure conditions abort the rollout and its
    deadline (within_s) is enforced; at the end the last stage and every must_hold_at_end
    stage must hold on the last frame. Lifts and disturbances are measured from frames[0].
    home: the arm's home (radians) for at_home, default the scene robot's. Raises
    ValueError for no frames (misuse); a failed rollout is a result."""
    if not frames:
        raise ValueError("evaluate_rubric needs at least one frame")
    tol = tolerances or Tolerances()
    if home is None and any(
        c.checker == "at_home" for s in rubric.stages for c in (s.call, *s.fail_if)
    ):
        home = get_robot(scene.robot.name).home
    first = frames[0]
    first_view = view_of(first, scene)
    manipulated = rubric.manipulated()

    def context(i: int) -> CheckContext:
        frame = frames[i]
        return CheckContext(
            scene=scene,
            frame=frame,
            view=first_view if i == 0 else view_of(frame, scene),
            first=first,
            first_view=first_view,
            previous=frames[i - 1] if i > 0 else None,
            tolerances=tol,
            home=None if home is None else tuple(float(q) for q in home),
            manipulated=manipulated,
        )

    stages = rubric.stages
    k, started, passed = 0, first.t, []

    def fail(stage: RubricStage, reason: str, i: int) -> RubricResult:
        return RubricResult(False, k, stage.name, reason, i, tuple(passed))

    for i, frame in enumerate(frames):
        if k == len(stages):
            break
        ctx = context(i)
        while k < len(stages):
            stage = stages[k]
            for cond in stage.fail_if:
                if _holds(cond, ctx) != cond.negated:
                    return fail(stage, f"failure condition {cond} at t={frame.t:.3f}s", i)
            if _holds(stage.call, ctx):
                passed.append(i)
                k, started = k + 1, frame.t
                continue
            if stage.within_s is not None and frame.t - started > stage.within_s:
                return fail(stage, f"{stage.call} not satisfied within {stage.within_s:g}s", i)
            break
    last = len(frames) - 1
    if k < len(stages):
        stage = stages[k]
        return fail(stage, f"{stage.call} never satisfied", last)
    ctx = context(last)
    for j, stage in enumerate(stages):
        if (stage.must_hold_at_end or j == len(stages) - 1) and not _holds(stage.call, ctx):
            return RubricResult(
                False,
                k,
                stage.name,
                f"{stage.call} no longer holds at the end",
                last,
                tuple(passed),
            )
    return RubricResult(True, k, None, f"all {k} stages passed", passed[-1], tuple(passed))


__all__ = [
    "CHECKERS",
    "CheckContext",
    "Checker",
    "CheckerCall",
    "Param",
    "Rubric",
    "RubricResult",
    "RubricStage",
    "compile_rubric",
    "default_rubric",
    "evaluate_rubric",
]
