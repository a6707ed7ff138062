"""Unit tests of the task specification (services/planner/taskspec/spec.py): the two examples'
specs, goal validation that fails closed (already satisfied, contradictions, cycles, scene
facts as goals, rubrics that skip a goal) and loading a manifest or scene file."""

from __future__ import annotations

import json

import pytest

from services.core.manifest import parse_manifest
from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError
from services.planner.taskspec.rubric import default_rubric
from services.planner.taskspec.spec import build_task_spec, load_scene
from services.planner.taskspec.translators import TaskSpecDraft
from services.scene.compose import compose_scene
from tests.factories.paths import REPO_ROOT

ROOT = REPO_ROOT
EXAMPLES = ROOT / "examples"


def example_scene(name: str) -> SceneDescription:
    return compose_scene(parse_manifest((EXAMPLES / name / "manifest.json").read_text()))


class StubTranslator:
    """Replies with fixed goals (and rubric), whatever the instruction."""

    name = "stub"

    def __init__(self, goals: list[str], rubric=None) -> None:
        self.draft = TaskSpecDraft(goals=goals, rubric=rubric)

    def translate(self, instruction: str, scene: SceneDescription) -> TaskSpecDraft:
        return self.draft


# --- the examples -------------------------------------------------------------------------


def test_block_into_bowl_spec():
    scene = example_scene("block_into_bowl")
    spec = build_task_spec(scene.instruction, scene)
    data = spec.to_json()
    assert data["goals"] == ["In(blue_block, red_bowl)"]
    assert data["translator"] == "offline"
    assert data["instruction"] == "put the blue block into the red bowl"
    assert data["initial_state"][:3] == [
        "On(blue_block, table)",
        "On(red_bowl, table)",
        "HandEmpty()",
    ]
    names = [s["name"] for s in data["rubric"]["stages"]]
    assert names == ["reach", "grasp", "lift", "transport", "place", "release", "settle"]
    assert json.loads(json.dumps(data)) == data


def test_fruit_packing_spec_has_a_stage_sequence_per_fruit():
    scene = example_scene("fruit_packing")
    spec = build_task_spec(scene.instruction, scene)
    assert [str(g) for g in spec.goals] == ["On(banana, red_plate)", "On(peach, red_plate)"]
    checkers = [(s.checker, s.args[:2]) for s in spec.rubric.stages]
    assert ("on", ("banana", "red_plate")) in checkers
    assert ("on", ("peach", "red_plate")) in checkers
    assert spec.rubric == default_rubric(list(spec.goals), scene)


# --- failing closed ------------------------------------------------------------------------


def test_goals_that_already_hold_fail_closed():
    scene = example_scene("fruit_packing")
    with pytest.raises(TaskSpecError, match="already holds in the initial scene"):
        build_task_spec("put the banana on the table", scene)


@pytest.mark.parametrize(
    ("goals", "reason"),
    [
        (["On(banana, red_plate)", "On(banana, peach)"], "contradicts On(banana, red_plate)"),
        (["On(banana, peach)", "On(peach, banana)"], "cycle: banana -> peach -> banana"),
        (["On(banana, peach)", "On(peach, red_plate)", "On(red_plate, peach)"], "cycle"),
        (["Holding(banana)", "Holding(peach)"], "cannot hold"),
        (["Holding(banana)", "On(banana, red_plate)"], "contradicts"),
        (["Movable(banana)"], "describes the scene"),
        (["HandEmpty()"], "describes the scene"),
        (["On(apple, red_plate)"], "unknown object 'apple'"),
        (["On(banana)"], "takes 2 argument(s)"),
        (["Atop(banana, red_plate)"], "unknown predicate"),
        ([], "non-empty list"),
        (["Near(peach, red_plate)"], "no default rubric stages for Near(peach, red_plate)"),
    ],
)
def test_malformed_goal_sets_fail_closed(goals, reason):
    with pytest.raises(TaskSpecError) as exc:
        build_task_spec("x", example_scene("fruit_packing"), translator=StubTranslator(goals))
    assert reason in str(exc.value)


def test_repeated_goals_are_kept_once():
    goals = ["On(banana, red_plate)", "On(banana, red_plate)"]
    spec = build_task_spec("x", example_scene("fruit_packing"), translator=StubTranslator(goals))
    assert spec.goals == (Atom("On", ("banana", "red_plate")),)


def test_a_translator_rubric_must_check_every_goal():
    scene = example_scene("fruit_packing")
    goals = ["On(banana, red_plate)", "On(peach, red_plate)"]
    only_banana = default_rubric([Atom.parse(goals[0])], scene).to_json()
    with pytest.raises(TaskSpecError, match=r"never checks On\(peach, red_plate\)"):
        build_task_spec("x", scene, translator=StubTranslator(goals, only_banana))
    both = default_rubric([Atom.parse(g) for g in goals], scene).to_json()
    spec = build_task_spec("x", scene, translator=StubTranslator(goals, both))
    assert spec.rubric.to_json() == both


def test_a_translator_rubric_is_compiled_against_the_scene():
    rubric = [{"name": "grab", "checker": "grasped", "args": ["apple"]}]
    with pytest.raises(TaskSpecError, match="apple"):
        build_task_spec(
            "x",
            example_scene("fruit_packing"),
            translator=StubTranslator(["Holding(banana)"], rubric),
        )


def test_blank_instruction_and_unknown_translator_fail_closed():
    scene = example_scene("fruit_packing")
    with pytest.raises(TaskSpecError, match="instruction: is empty"):
        build_task_spec("  ", scene)
    with pytest.raises(TaskSpecError, match="unknown translator 'magic'"):
        build_task_spec(scene.instruction, scene, translator="magic")


# --- loading a workspace file ----------------------------------------------------------------


def test_load_scene_validates_the_scene(tmp_path):
    data = json.loads((EXAMPLES / "fruit_packing" / "manifest.json").read_text())
    data["objects"][1]["initial_pose"]["position"] = list(
        data["objects"][0]["initial_pose"]["position"]
    )  # the peach inside the banana
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(data))
    with pytest.raises(Exception, match=r"interpenetrat|penetrat"):
        load_scene(path)
