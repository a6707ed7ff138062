"""Unit tests of the staged rubric (services/planner/taskspec/rubric.py, recording.py): each of
the thirteen checkers just inside and just outside its threshold, compilation failing closed
with paths, the JSON round trip, the default rubric, evaluation semantics on hand-made frames,
and scripted pybullet rollouts: a pick-and-place passes, a drop fails at transport, a missed
grasp fails at grasp."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.planner.sim.world import World
from services.planner.taskspec import (
    CHECKERS,
    Atom,
    Rubric,
    RubricStage,
    SimFrame,
    TaskSpecError,
    Tolerances,
    compile_rubric,
    default_rubric,
    evaluate_rubric,
    record_frame,
    view_of,
)
from services.planner.taskspec.rubric import CheckContext, CheckerCall
from services.robots import get_robot
from tests.factories.scene import make_manifest_dict, make_scene
from tests.unit.planner.sim.test_world import TOP_DOWN, grasp_scene

EPS = 1e-4
TOL = Tolerances()
HOME = tuple(get_robot("panda").home)
UNTOUCHED = (1.0, 0.0, 0.0, 0.0)


def scene_with_obstacle():
    """make_scene()'s block (0.5, 0.1) and fixed bowl (0.5, -0.15), plus a movable green block
    at (0.35, -0.1) that no task should touch."""
    objects = make_manifest_dict()["objects"] + [
        {
            "name": "green_block",
            "asset": "block",
            "size_m": [0.04, 0.04, 0.04],
            "initial_pose": {"position": [0.35, -0.1, 0.02]},
        }
    ]
    return make_scene(objects=objects)


SCENE = scene_with_obstacle()


def make_frame(
    t: float = 0.0,
    *,
    tcp=(0.5, 0.1, 0.3),
    opening: float = 1.0,
    pinched=(),
    contacts=(),
    arm=HOME,
    velocities=None,
    **positions,
) -> SimFrame:
    """A frame of SCENE with objects at their initial poses except `positions` (name=xyz or
    name=(xyz, wxyz))."""
    objects = {}
    for obj in SCENE.objects:
        pose = positions.get(obj.name)
        if pose is None:
            pose = (obj.initial_pose.position, obj.initial_pose.orientation_wxyz)
        elif len(pose) == 3:
            pose = (tuple(pose), UNTOUCHED)
        objects[obj.name] = (tuple(pose[0]), tuple(pose[1]))
    return SimFrame(
        t=t,
        objects=objects,
        tcp=(tuple(tcp), TOP_DOWN),
        gripper_opening=opening,
        finger_contacts=frozenset(pinched),
        joint_positions=(*arm, 0.04, 0.04),
        joint_velocities=(0.0,) * (len(arm) + 2),
        contacts=frozenset(tuple(sorted(pair)) for pair in contacts),
        arm_positions=tuple(arm),
        object_velocities=velocities or {},
    )


FIRST = make_frame()


def check(checker: str, *args, frame: SimFrame, previous=None, manipulated=("blue_block",)):
    ctx = CheckContext(
        scene=SCENE,
        frame=frame,
        view=view_of(frame, SCENE),
        first=FIRST,
        first_view=view_of(FIRST, SCENE),
        previous=previous,
        tolerances=TOL,
        home=HOME,
        manipulated=frozenset(manipulated),
    )
    return CHECKERS[checker].check(ctx, args)


def tilted(deg: float):
    half = math.radians(deg) / 2
    return (math.cos(half), math.sin(half), 0.0, 0.0)


# --- the thirteen checkers -------------------------------------------------------------------


def test_there_are_exactly_thirteen_documented_checkers():
    assert sorted(CHECKERS) == sorted(
        [
            "gripper_near",
            "grasped",
            "lifted",
            "above",
            "on",
            "inside",
            "upright",
            "released",
            "settled",
            "static_objects_undisturbed",
            "no_collision_with",
            "at_home",
            "pushed_into_region",
        ]
    )
    assert all(c.description and c.params for c in CHECKERS.values())


@pytest.mark.parametrize("d, expected", [(0.05 - EPS, True), (0.05 + EPS, False)])
def test_gripper_near(d, expected):
    frame = make_frame(tcp=(0.5, 0.1, 0.02 + d))
    assert check("gripper_near", "blue_block", 0.05, frame=frame) is expected


@pytest.mark.parametrize(
    "pinched, expected", [(("blue_block",), True), ((), False), (("green_block",), False)]
)
def test_grasped(pinched, expected):
    assert check("grasped", "blue_block", frame=make_frame(pinched=pinched)) is expected


@pytest.mark.parametrize("dz, expected", [(0.03 + EPS, True), (0.03 - EPS, False)])
def test_lifted_is_measured_from_the_first_frame(dz, expected):
    frame = make_frame(blue_block=(0.5, 0.1, 0.02 + dz))
    assert check("lifted", "blue_block", 0.03, frame=frame) is expected


@pytest.mark.parametrize(
    "x, bottom, expected",
    [
        (0.5, 0.06 + 0.01 + EPS, True),
        (0.5, 0.06 + 0.01 - EPS, False),  # not clear of the bowl's rim
        (0.5 + 0.08 - TOL.footprint_margin_m - EPS, 0.1, True),
        (0.5 + 0.08 - TOL.footprint_margin_m + EPS, 0.1, False),  # beside the bowl
    ],
)
def test_above(x, bottom, expected):
    frame = make_frame(blue_block=(x, -0.15, bottom + 0.02))
    assert check("above", "blue_block", "red_bowl", 0.01, frame=frame) is expected


@pytest.mark.parametrize(
    "bottom, expected", [(TOL.z_tolerance_m - EPS, True), (TOL.z_tolerance_m + EPS, False)]
)
def test_on(bottom, expected):
    frame = make_frame(blue_block=(0.5, 0.1, bottom + 0.02))
    assert check("on", "blue_block", "table", frame=frame) is expected


@pytest.mark.parametrize("bottom, expected", [(0.06 - EPS, True), (0.06 + EPS, False)])
def test_inside(bottom, expected):
    frame = make_frame(blue_block=(0.5, -0.15, bottom + 0.02))
    assert check("inside", "blue_block", "red_bowl", frame=frame) is expected


@pytest.mark.parametrize("tilt, expected", [(9.9, True), (10.1, False)])
def test_upright(tilt, expected):
    frame = make_frame(blue_block=((0.5, 0.1, 0.02), tilted(tilt)))
    assert check("upright", "blue_block", 10.0, frame=frame) is expected


@pytest.mark.parametrize(
    "pinched, contacts, expected",
    [
        ((), (), True),
        ((), [("blue_block", "table")], True),
        (("blue_block",), (), False),
        ((), [("robot", "blue_block")], False),  # still touched by a finger
    ],
)
def test_released(pinched, contacts, expected):
    frame = make_frame(pinched=pinched, contacts=contacts)
    assert check("released", "blue_block", frame=frame) is expected


@pytest.mark.parametrize("speed, expected", [(0.02 - EPS, True), (0.02 + EPS, False)])
def test_settled_from_recorded_velocities(speed, expected):
    frame = make_frame(velocities={"blue_block": ((0.0, speed, 0.0), (0.0, 0.0, 0.0))})
    assert check("settled", "blue_block", 0.02, frame=frame) is expected


@pytest.mark.parametrize("moved, expected", [(0.002 - EPS, True), (0.002 + EPS, False)])
def test_settled_from_finite_differences_without_velocities(moved, expected):
    previous = make_frame(t=1.0)
    frame = make_frame(t=1.1, blue_block=(0.5, 0.1 + moved, 0.02))
    assert check("settled", "blue_block", 0.02, frame=frame, previous=previous) is expected


@pytest.mark.parametrize("moved, expected", [(0.02 - EPS, True), (0.02 + EPS, False)])
def test_static_objects_undisturbed_ignores_what_the_rubric_moves(moved, expected):
    frame = make_frame(green_block=(0.35 + moved, -0.1, 0.02), blue_block=(0.1, 0.1, 0.3))
    assert check("static_objects_undisturbed", 0.02, frame=frame) is expected


@pytest.mark.parametrize(
    "contacts, expected",
    [((), True), ([("blue_block", "robot")], True), ([("red_bowl", "robot")], False)],
)
def test_no_collision_with(contacts, expected):
    frame = make_frame(contacts=contacts)
    assert check("no_collision_with", "red_bowl", frame=frame) is expected


@pytest.mark.parametrize("dq, expected", [(0.05 - EPS, True), (0.05 + EPS, False)])
def test_at_home(dq, expected):
    arm = list(HOME)
    arm[3] += dq
    assert check("at_home", 0.05, frame=make_frame(arm=arm)) is expected


REGION = ((0.55, 0.65), (0.0, 0.2))


@pytest.mark.parametrize(
    "x, z, expected",
    [
        (0.55 + EPS, 0.02, True),
        (0.55 - EPS, 0.02, False),
        (0.6, 0.02 + TOL.z_tolerance_m + EPS, False),  # carried, not pushed
    ],
)
def test_pushed_into_region(x, z, expected):
    frame = make_frame(blue_block=(x, 0.1, z))
    assert check("pushed_into_region", "blue_block", REGION, frame=frame) is expected


# --- compilation ---------------------------------------------------------------------------------


def stage(name="s", checker="grasped", args=("blue_block",), **extra) -> dict:
    return {"name": name, "checker": checker, "args": list(args), **extra}


def compile_errors(data) -> list[dict]:
    with pytest.raises(TaskSpecError) as exc:
        compile_rubric(data, SCENE)
    return exc.value.errors


@pytest.mark.parametrize(
    "bad, path, message",
    [
        (stage(checker="teleported"), "rubric[1].checker", "unknown checker 'teleported'"),
        (stage(checker="lifted"), "rubric[1].args", "takes 2 argument(s), got 1"),
        (stage(args=("purple_block",)), "rubric[1].args[0]", "unknown object 'purple_block'"),
        (
            stage(checker="inside", args=("blue_block", "table")),
            "rubric[1].args[1]",
            "must be container",
        ),
        (stage(args=("red_bowl",)), "rubric[1].args[0]", "must be movable"),
        (stage(checker="lifted", args=("blue_block", -0.1)), "rubric[1].args[1]", ">= 0"),
        (stage(checker="lifted", args=("blue_block", "high")), "rubric[1].args[1]", "number"),
        (stage(checker="lifted", args=("blue_block", True)), "rubric[1].args[1]", "number"),
        (stage(checker="upright", args=("blue_block", 270)), "rubric[1].args[1]", "180"),
        (
            stage(checker="pushed_into_region", args=("blue_block", {"x": [1, 0], "y": [0, 1]})),
            "rubric[1].args[1]",
            "region",
        ),
        (stage(name="reach"), "rubric[1].name", "duplicate"),
        (stage(name=""), "rubric[1].name", "non-empty"),
        (stage(within_s=0), "rubric[1].within_s", "> 0"),
        (stage(speed=3), "rubric[1].speed", "unknown field"),
        (
            stage(fail_if=[{"checker": "released", "args": ["ghost"]}]),
            "rubric[1].fail_if[0].args[0]",
            "unknown object 'ghost'",
        ),
        (
            stage(fail_if=[{"checker": "released", "args": ["blue_block"], "negated": "yes"}]),
            "rubric[1].fail_if[0].negated",
            "true or false",
        ),
        ("grasp the block", "rubric[1]", "must be an object"),
    ],
)
def test_compile_fails_closed_with_the_path(bad, path, message):
    good = stage("reach", "gripper_near", ("blue_block", 0.05))
    errors = compile_errors([good, bad])
    assert [e["path"] for e in errors] == [path], errors
    assert message in errors[0]["message"]


def test_compile_reports_every_problem_and_refuses_empty_rubrics():
    errors = compile_errors([stage(checker="nope"), stage("t", args=("ghost",))])
    assert [e["path"] for e in errors] == ["rubric[0].checker", "rubric[1].args[0]"]
    assert compile_errors([])[0]["path"] == "rubric"
    assert compile_errors({"stages": [stage()], "extra": 1})[0]["path"] == "rubric.extra"


def test_compile_accepts_named_arguments_and_regions():
    data = [
        stage("push", "pushed_into_region", args=())
        | {"args": {"obj": "blue_block", "region": {"x": [0.55, 0.65], "y": [0.0, 0.2]}}},
        stage(
            "home",
            "at_home",
            (0.1,),
            within_s=5,
            must_hold_at_end=True,
            fail_if=[{"checker": "no_collision_with", "args": ["red_bowl"]}],
        ),
    ]
    rubric = compile_rubric(data, SCENE)
    assert rubric.stages[0].args == ("blue_block", REGION)
    assert rubric.stages[1] == RubricStage(
        "home", "at_home", (0.1,), (CheckerCall("no_collision_with", ("red_bowl",)),), 5.0, True
    )
    again = Rubric.from_json(json.loads(json.dumps(rubric.to_json())))
    assert again == rubric


def test_from_json_checks_structure_but_not_objects():
    assert Rubric.from_json([stage(args=("anything",))]).stages[0].args == ("anything",)
    with pytest.raises(TaskSpecError):
        Rubric.from_json([stage(checker="nope")])


# --- the default rubric ----------------------------------------------------------------------


def test_default_rubric_for_one_in_goal():
    rubric = default_rubric([Atom("In", ("blue_block", "red_bowl"))], SCENE)
    assert [(s.name, s.checker) for s in rubric.stages] == [
        ("reach", "gripper_near"),
        ("grasp", "grasped"),
        ("lift", "lifted"),
        ("transport", "above"),
        ("place", "inside"),
        ("release", "released"),
        ("settle", "settled"),
    ]
    undisturbed = CheckerCall("static_objects_undisturbed", (0.03,), negated=True)
    assert all(undisturbed in s.fail_if for s in rubric.stages)
    transport = rubric.stages[3]
    assert transport.args == ("blue_block", "red_bowl", 0.01)
    assert CheckerCall("grasped", ("blue_block",), negated=True) in transport.fail_if
    assert rubric.stages[4].must_hold_at_end
    assert compile_rubric(rubric.to_json(), SCENE) == rubric
    assert rubric.manipulated() == {"blue_block"}


def test_default_rubric_for_several_on_goals_names_stages_per_object():
    objects = make_manifest_dict()["objects"] + [
        {
            "name": "red_plate",
            "asset": "plate",
            "size_m": [0.22, 0.22, 0.027],
            "initial_pose": {"position": [0.35, 0.2, 0.0135]},
        }
    ]
    scene = make_scene(objects=objects)
    goals = [Atom.parse("On(blue_block, red_plate)"), Atom.parse("Holding(blue_block)")]
    names = [s.name for s in default_rubric(goals[:1], scene).stages]
    assert names[3:5] == ["transport", "place"]
    peach = {
        "name": "peach",
        "asset": "peach",
        "size_m": [0.07, 0.07, 0.063],
        "initial_pose": {"position": [0.6, 0.2, 0.0315]},
    }
    two = make_scene(objects=[*objects, peach])
    goals = [Atom.parse("On(blue_block, red_plate)"), Atom.parse("On(peach, red_plate)")]
    names = [s.name for s in default_rubric(goals, two).stages]
    assert names[:2] == ["reach:blue_block", "grasp:blue_block"]
    assert names[-2:] == ["settle:blue_block", "settle:peach"]


@pytest.mark.parametrize(
    "goal, path",
    [("Near(blue_block, red_bowl)", "goals[0]"), ("In(blue_block, table)", "goals[0].args[1]")],
)
def test_default_rubric_refuses_goals_it_cannot_stage(goal, path):
    with pytest.raises(TaskSpecError) as exc:
        default_rubric([Atom.parse(goal)], SCENE)
    assert exc.value.errors[0]["path"] == path


def test_default_rubric_refuses_two_placements_of_one_object():
    goals = [Atom.parse("In(blue_block, red_bowl)"), Atom.parse("On(blue_block, table)")]
    with pytest.raises(TaskSpecError) as exc:
        default_rubric(goals, SCENE)
    assert exc.value.errors[0]["path"] == "goals[1]"
    with pytest.raises(TaskSpecError, match="at least one goal"):
        default_rubric([], SCENE)


# --- evaluation semantics on hand-made frames -------------------------------------------------


def two_stage(**second) -> Rubric:
    return compile_rubric(
        [stage("grasp", "grasped"), stage("lift", "lifted", ("blue_block", 0.03), **second)],
        SCENE,
    )


HELD_HIGH = {"pinched": ("blue_block",), "blue_block": (0.5, 0.1, 0.1)}


def test_stages_are_satisfied_in_order():
    frames = [FIRST, make_frame(1.0, **HELD_HIGH)]
    result = evaluate_rubric(two_stage(), frames, SCENE)
    assert result.success and result.stage_frames == (1, 1)  # both on one frame
    # Lifted before it is grasped does not count: the lift must come after.
    lifted_only = make_frame(1.0, blue_block=(0.5, 0.1, 0.1))
    grasped_low = make_frame(2.0, pinched=("blue_block",))
    result = evaluate_rubric(two_stage(), [FIRST, lifted_only, grasped_low], SCENE)
    assert not result.success
    assert (result.failed_stage, result.stages_passed, result.frame_index) == ("lift", 1, 2)
    assert "never satisfied" in result.reason


def test_a_failure_condition_aborts_while_its_stage_is_pending():
    rubric = two_stage(fail_if=[{"checker": "grasped", "args": ["blue_block"], "negated": True}])
    frames = [
        FIRST,
        make_frame(1.0, pinched=("blue_block",)),
        make_frame(2.0),
        make_frame(3.0, **HELD_HIGH),
    ]
    result = evaluate_rubric(rubric, frames, SCENE)
    assert (result.failed_stage, result.frame_index) == ("lift", 2)
    assert "not grasped(blue_block)" in result.reason


def test_a_stage_must_pass_within_its_deadline():
    frames = [
        FIRST,
        make_frame(1.0, pinched=("blue_block",)),
        make_frame(3.0, pinched=("blue_block",)),
        make_frame(3.5, **HELD_HIGH),
    ]
    assert evaluate_rubric(two_stage(within_s=2.5), frames, SCENE).success
    result = evaluate_rubric(two_stage(within_s=1.5), frames, SCENE)
    assert (result.failed_stage, result.frame_index) == ("lift", 2)
    assert "within 1.5s" in result.reason


def test_the_last_stage_must_still_hold_at_the_end():
    frames = [FIRST, make_frame(1.0, **HELD_HIGH), make_frame(2.0)]
    result = evaluate_rubric(two_stage(), frames, SCENE)
    assert not result.success and result.stages_passed == 2
    assert result.failed_stage == "lift" and "at the end" in result.reason


def test_evaluation_needs_frames():
    with pytest.raises(ValueError):
        evaluate_rubric(two_stage(), [], SCENE)


# --- scripted pybullet rollouts ------------------------------------------------------------------


def scripted_rollout(
    *, drop_mid_transport=False, close_high_m=0.0
) -> tuple[list[SimFrame], object]:
    """A Panda's top-down pick of the block into the bowl, recording a frame every 10 steps:
    approach, descend, close, lift, carry above the bowl, lower, open, retreat. Optionally open
    the gripper halfway to the bowl, or close it close_high_m above the grasp (on nothing)."""
    scene = grasp_scene("panda")
    frames: list[SimFrame] = []
    with World(scene) as world:
        steps = 0

        def run(n: int) -> None:
            nonlocal steps
            for _ in range(n // 10):
                world.step(10)
                steps += 10
                frames.append(record_frame(world, steps * world.time_step_s))

        def move(position, n: int, speed: float = 1.0) -> None:
            ik = world.inverse_kinematics(position, TOP_DOWN)
            assert ik.success, ik
            world.command_arm(ik.joint_positions, velocity_scale=speed)
            run(n)

        frames.append(record_frame(world, 0.0))
        run(60)
        block, _ = world.object_pose("blue_block")
        bowl, _ = world.object_pose("red_bowl")
        grasp_at = block + np.array([0.0, 0.0, 0.005 + close_high_m])
        move(grasp_at + np.array([0, 0, 0.145]), 240)
        move(grasp_at, 360)
        world.set_gripper(0.0)
        run(240)
        move(grasp_at + np.array([0, 0, 0.145]), 480)
        carry = np.array([bowl[0], bowl[1], grasp_at[2] + 0.145])
        if drop_mid_transport:
            move(carry, 60, speed=0.2)  # part of the way: well short of the bowl
            world.set_gripper(1.0)
            run(240)
        move(carry, 480, speed=0.2)
        move(carry - np.array([0, 0, 0.1]), 360)
        world.set_gripper(1.0)
        run(240)
        move(carry + np.array([0, 0, 0.05]), 360)
        run(120)
    return frames, scene


GOAL = [Atom("In", ("blue_block", "red_bowl"))]


def test_a_scripted_pick_and_place_passes_the_default_rubric():
    frames, scene = scripted_rollout()
    assert any(f.finger_contacts == {"blue_block"} for f in frames)  # the pinch is seen
    result = evaluate_rubric(default_rubric(GOAL, scene), frames, scene)
    assert result.success, result
    assert result.stages_passed == 7
    assert list(result.stage_frames) == sorted(result.stage_frames)
    grasp_frame = frames[result.stage_frames[1]]
    assert grasp_frame.gripper_opening < 0.9


def test_dropping_the_block_mid_transport_fails_at_transport():
    frames, scene = scripted_rollout(drop_mid_transport=True)
    result = evaluate_rubric(default_rubric(GOAL, scene), frames, scene)
    assert not result.success
    assert result.failed_stage == "transport", result
    assert "not grasped(blue_block)" in result.reason
    assert result.stages_passed == 3


def test_closing_above_the_block_fails_at_grasp():
    frames, scene = scripted_rollout(close_high_m=0.04)
    result = evaluate_rubric(default_rubric(GOAL, scene), frames, scene)
    assert (result.success, result.failed_stage) == (False, "grasp"), result
