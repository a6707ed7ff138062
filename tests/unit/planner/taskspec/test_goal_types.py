"""The target types of On and In, checked for every translator's goals (issue 18 item 7b):
check_atom, the LLM reply parser, build_task_spec with any Translator and compile_rubric
all refuse a goal whose target cannot hold the object, naming the argument."""

from __future__ import annotations

import json

import pytest

from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError, check_atom
from services.planner.taskspec.rubric import compile_rubric
from services.planner.taskspec.spec import build_task_spec
from services.planner.taskspec.translators import TaskSpecDraft
from services.planner.taskspec.translators.llm import parse_reply
from tests.factories.scene import make_manifest_dict, make_scene


def scene_with_fixtures() -> SceneDescription:
    """make_scene()'s block and (fixed) bowl, plus a fixed lamp (no type but fixed), a
    fixed shelf (a surface) and a movable peach."""
    objects = make_manifest_dict()["objects"] + [
        {
            "name": "lamp",
            "asset": "lamp.obj",
            "size_m": [0.08, 0.08, 0.3],
            "initial_pose": {"position": [0.65, 0.2, 0.15]},
            "movable": False,
        },
        {
            "name": "shelf",
            "asset": "shelf.obj",
            "size_m": [0.3, 0.15, 0.1],
            "initial_pose": {"position": [0.65, -0.2, 0.05]},
            "movable": False,
        },
        {
            "name": "peach",
            "asset": "peach",
            "size_m": [0.07, 0.07, 0.063],
            "initial_pose": {"position": [0.4, 0.25, 0.0315]},
        },
    ]
    return make_scene(objects=objects)


SCENE = scene_with_fixtures()


@pytest.mark.parametrize(
    "text",
    [
        "On(blue_block, shelf)",  # a fixed surface
        "On(blue_block, peach)",  # stacking onto a movable object
        "On(peach, red_bowl)",  # a container (onto its rim or lid)
        "On(peach, table)",
        "In(blue_block, red_bowl)",
    ],
)
def test_supports_and_containers_are_valid_targets(text):
    check_atom(Atom.parse(text), SCENE, path="goal")


@pytest.mark.parametrize(
    "text, message",
    [
        ("On(blue_block, lamp)", "must be support (a surface, a container or a movable"),
        ("In(blue_block, peach)", "must be container; 'peach' is movable"),
        ("In(peach, shelf)", "must be container; 'shelf' is surface"),
        ("In(peach, lamp)", "must be container; 'lamp' is fixed, no type"),
    ],
)
def test_a_mistyped_target_fails_closed_at_the_target_argument(text, message):
    with pytest.raises(TaskSpecError) as exc:
        check_atom(Atom.parse(text), SCENE, path="goal")
    assert exc.value.errors[0]["path"] == "goal.args[1]"
    assert message in exc.value.message


def test_the_llm_reply_is_refused_for_a_mistyped_target():
    reply = json.dumps({"goals": ["On(peach, shelf)", "On(blue_block, lamp)"], "rubric": None})
    with pytest.raises(TaskSpecError) as exc:
        parse_reply(reply, SCENE)
    assert exc.value.errors[0]["path"] == "goals[1].args[1]"
    assert "'lamp' is fixed, no type" in exc.value.message


class FixedDraft:
    """A translator that answers one draft whatever the instruction (any translator: the
    checker, not the translator, has the last word)."""

    name = "fixed"

    def __init__(self, goals: list[str]) -> None:
        self.goals = goals

    def translate(self, instruction: str, scene: SceneDescription) -> TaskSpecDraft:
        return TaskSpecDraft(goals=list(self.goals))


@pytest.mark.parametrize("goal", ["On(peach, lamp)", "In(peach, blue_block)"])
def test_build_task_spec_refuses_a_mistyped_goal_from_any_translator(goal):
    with pytest.raises(TaskSpecError) as exc:
        build_task_spec("put the peach there", SCENE, translator=FixedDraft([goal]))
    assert exc.value.errors[0]["path"] == "goals[0].args[1]"


def test_build_task_spec_accepts_a_well_typed_goal_from_any_translator():
    spec = build_task_spec(
        "put the peach there", SCENE, translator=FixedDraft(["On(peach, shelf)"])
    )
    assert [str(g) for g in spec.goals] == ["On(peach, shelf)"]


def test_a_rubric_on_stage_with_a_fixed_untyped_target_fails_closed():
    stage = {"name": "placed", "checker": "on", "args": ["peach", "lamp"]}
    with pytest.raises(TaskSpecError) as exc:
        compile_rubric({"stages": [stage]}, SCENE)
    assert exc.value.errors[0]["path"] == "rubric[0].args[1]"
    assert "surface must be support" in exc.value.message
