"""Unit tests of the offline translator (services/planner/taskspec/translators/offline.py): every
instruction/scene case of taskspec_cases.json (paraphrases, categories, colours, sizes,
several objects, stacking, and negatives that must fail closed naming the phrase), an
accuracy report over them, and the translator registry."""

from __future__ import annotations

import copy
import json
from collections import Counter
from functools import cache
from pathlib import Path

import pytest

from services.core.manifest import parse_manifest
from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError, check_atom
from services.planner.taskspec.translators import TaskSpecDraft, Translator, get_translator
from services.planner.taskspec.translators.offline import OfflineTranslator, translate_offline
from services.scene.compose import compose_scene
from tests.factories.paths import REPO_ROOT

ROOT = REPO_ROOT
CASES = json.loads((Path(__file__).with_name("taskspec_cases.json")).read_text())


def example_manifest(name: str) -> dict:
    return json.loads((ROOT / "examples" / name / "manifest.json").read_text())


def make_scene(objects: list[dict]) -> SceneDescription:
    """The block_into_bowl workspace with `objects` ({name, asset, size_m[, movable]}) set
    out on a grid on the table (rows 20 cm apart, columns 15 cm), resting at z = height/2."""
    data = copy.deepcopy(example_manifest("block_into_bowl"))
    data.pop("randomisation")
    data["objects"] = [
        {
            "name": o["name"],
            "asset": o["asset"],
            "size_m": o["size_m"],
            "movable": o.get("movable", True),
            "initial_pose": {
                "position": [0.35 + 0.15 * (i % 3), -0.3 + 0.2 * (i // 3), o["size_m"][2] / 2]
            },
        }
        for i, o in enumerate(objects)
    ]
    return compose_scene(parse_manifest(data))


@cache
def case_scene(name: str) -> SceneDescription:
    spec = CASES["scenes"][name]
    if "example" in spec:
        return compose_scene(parse_manifest(example_manifest(spec["example"])))
    return make_scene(spec["objects"])


def run_case(case: dict) -> tuple[bool, str]:
    """(passed, what happened) of one case through the offline translator."""
    scene = case_scene(case["scene"])
    instruction = case["instruction"] or scene.instruction
    try:
        goals = [str(g) for g in translate_offline(instruction, scene)]
    except TaskSpecError as exc:
        if "error" in case:
            return case["error"] in str(exc), f"error: {exc}"
        return False, f"unexpected error: {exc}"
    if "error" in case:
        return False, f"expected an error with {case['error']!r}, got {goals}"
    return goals == case["goals"], f"goals {goals}"


def test_cases_cover_what_the_brief_asks():
    cases = CASES["cases"]
    tags = Counter(t for c in cases for t in c["tags"])
    assert len(cases) >= 40
    assert sum("error" in c for c in cases) >= 12
    for tag in ("paraphrase", "category", "colour", "size", "multiple", "stacking", "example"):
        assert tags[tag] >= 2, tag
    assert len({c["id"] for c in cases}) == len(cases)


@pytest.mark.parametrize("case", CASES["cases"], ids=[c["id"] for c in CASES["cases"]])
def test_offline_case(case):
    passed, detail = run_case(case)
    assert passed, f"{case['instruction']!r}: {detail}"


def test_offline_accuracy_report(capsys):
    results = [(case, *run_case(case)) for case in CASES["cases"]]
    positives = [r for r in results if "error" not in r[0]]
    negatives = [r for r in results if "error" in r[0]]
    lines = [
        f"offline translator: {sum(r[1] for r in results)}/{len(results)} cases",
        f"  goals exact:       {sum(r[1] for r in positives)}/{len(positives)}",
        f"  failed closed:     {sum(r[1] for r in negatives)}/{len(negatives)}",
    ]
    by_tag: dict[str, list[bool]] = {}
    for case, passed, _ in results:
        for tag in case["tags"]:
            by_tag.setdefault(tag, []).append(passed)
    lines += [f"  {tag:<11} {sum(v)}/{len(v)}" for tag, v in sorted(by_tag.items())]
    lines += [f"  MISS {c['id']}: {detail}" for c, passed, detail in results if not passed]
    with capsys.disabled():
        print("\n" + "\n".join(lines))
    assert all(passed for _, passed, _ in results)


def test_every_goal_of_a_positive_case_checks_against_its_scene():
    for case in CASES["cases"]:
        if "error" in case:
            continue
        scene = case_scene(case["scene"])
        for text in case["goals"]:
            check_atom(Atom.parse(text), scene)


def test_the_two_examples_give_the_papers_goals():
    bowl = case_scene("block_into_bowl")
    fruit = case_scene("fruit_packing")
    assert [str(g) for g in translate_offline(bowl.instruction, bowl)] == [
        "In(blue_block, red_bowl)"
    ]
    assert [str(g) for g in translate_offline(fruit.instruction, fruit)] == [
        "On(banana, red_plate)",
        "On(peach, red_plate)",
    ]


def test_errors_carry_the_instruction_path():
    with pytest.raises(TaskSpecError) as exc:
        translate_offline("put the teapot on the plate", case_scene("kitchen"))
    assert exc.value.errors == [
        {
            "path": "instruction",
            "message": "'the teapot': no object in the scene is called 'teapot'",
        }
    ]


def test_translation_is_deterministic_and_ignores_case_and_spacing():
    scene = case_scene("kitchen")
    a = translate_offline("Put  the FRUITS   on the Plate", scene)
    b = translate_offline("put the fruits on the plate", scene)
    assert a == b == [Atom("On", ("banana", "plate")), Atom("On", ("peach", "plate"))]


def test_size_words_rank_among_the_matching_objects_only():
    # Only one yellow thing is a bowl: "the big yellow bowl" is that bowl, although the red
    # bowl is bigger.
    scene = case_scene("kitchen")
    assert translate_offline("put the banana in the big yellow bowl", scene) == [
        Atom("In", ("banana", "yellow_bowl"))
    ]


def test_translator_interface_and_registry():
    translator = get_translator()
    assert isinstance(translator, OfflineTranslator)
    assert isinstance(translator, Translator)
    scene = case_scene("fruit_packing")
    draft = translator.translate(scene.instruction, scene)
    assert isinstance(draft, TaskSpecDraft)
    assert draft.goals == ["On(banana, red_plate)", "On(peach, red_plate)"]
    assert draft.rubric is None
    with pytest.raises(ValueError, match="unknown translator 'gpt'"):
        get_translator("gpt")
