"""Unit tests of the TAMP domain and skeleton search (services/planner/tamp/domain.py) on the
shipped BlockIntoBowl and FruitPacking scenes: shortest skeletons first, free continuous
symbols, infeasible goals as results, malformed input raising."""

from __future__ import annotations

import json

import pytest

from services.core.scene import SceneDescription
from services.planner.tamp.domain import INITIAL_CONF, enumerate_skeletons
from services.planner.taskspec import Atom, TaskSpecError, initial_state, object_types
from tests.factories.paths import EXAMPLES


def load(example: str) -> SceneDescription:
    return SceneDescription.model_validate(
        json.loads((EXAMPLES / example / "scene.json").read_text())
    )


def search(example: str, goals: list[str], **kwargs):
    scene = load(example)
    return enumerate_skeletons(
        initial_state(scene), [Atom.parse(g) for g in goals], object_types(scene), **kwargs
    )


def test_block_into_bowl_first_skeleton():
    result = search("block_into_bowl", ["In(blue_block, red_bowl)"])
    assert result.success and result.reason is None
    first = result.skeletons[0]
    assert first.operators == ("MoveFree", "Pick", "MoveHolding", "Place")
    assert [s.objects for s in first.steps] == [
        (),
        ("blue_block",),
        ("blue_block",),
        ("blue_block", "red_bowl"),
    ]
    move, pick, carry, place = first.steps
    # Continuous parameters are free symbols, chained through the plan.
    assert move.arg("q1") == INITIAL_CONF
    assert move.arg("q2") == pick.arg("q") == carry.arg("q1")
    assert carry.arg("q2") == place.arg("q")
    assert pick.arg("grasp") == place.arg("grasp")
    assert set(first.free_symbols.values()) == {"conf", "grasp", "placement"}
    assert all(sym.startswith("?") for sym in first.free_symbols)
    lengths = [len(s) for s in result.skeletons]
    assert lengths == sorted(lengths) and len(result.skeletons) <= 5


def test_fruit_packing_two_picks_first():
    result = search("fruit_packing", ["On(banana, red_plate)", "On(peach, red_plate)"])
    first = result.skeletons[0]
    assert len(first) == 8
    assert result.expanded < 1000  # the canonical-state pruning keeps the search small
    picks = [s.arg("obj") for s in first.steps if s.operator == "Pick"]
    places = [(s.arg("obj"), s.arg("target")) for s in first.steps if s.operator == "Place"]
    assert sorted(picks) == ["banana", "peach"]
    assert sorted(places) == [("banana", "red_plate"), ("peach", "red_plate")]
    # Both orders are equally short and both are found before longer skeletons.
    orders = {
        tuple(s.arg("obj") for s in k.steps if s.operator == "Pick")
        for k in result.skeletons
        if len(k) == 8
    }
    assert orders == {("banana", "peach"), ("peach", "banana")}


def test_every_pick_and_place_follows_a_move():
    result = search("fruit_packing", ["On(banana, red_plate)", "On(peach, red_plate)"], limit=5)
    for skeleton in result.skeletons:
        for i, step in enumerate(skeleton.steps):
            if step.operator in ("Pick", "Place", "Push"):
                assert skeleton.steps[i - 1].operator in ("MoveFree", "MoveHolding")


def test_impossible_goal_is_a_result():
    result = search("fruit_packing", ["Holding(banana)", "Holding(peach)"])
    assert not result.success and result.skeletons == ()
    assert "unreachable" in result.reason and result.expanded > 0


def test_length_bound_reason():
    result = search(
        "fruit_packing", ["On(banana, red_plate)", "On(peach, red_plate)"], max_length=5
    )
    assert not result.success and "at most 5 steps" in result.reason


def test_pose_goal_becomes_constraint():
    result = search("block_into_bowl", ["Near(blue_block, red_bowl)"])
    first = result.skeletons[0]
    assert first.operators[-1] in ("Push", "Place")
    assert first.pose_constraints == ((len(first) - 1, Atom("Near", ("blue_block", "red_bowl"))),)


def test_goal_already_true():
    result = search("block_into_bowl", ["On(blue_block, table)"])
    assert result.success and len(result.skeletons[0]) == 0


@pytest.mark.parametrize(
    "goals, kwargs, error",
    [
        (["In(blue_block, nowhere)"], {}, TaskSpecError),
        (["Flying(blue_block)"], {}, TaskSpecError),
        (["In(blue_block)"], {}, TaskSpecError),
        (["In(blue_block, red_bowl)"], {"max_length": 0}, ValueError),
        (["In(blue_block, red_bowl)"], {"limit": 0}, ValueError),
    ],
)
def test_misuse_raises(goals, kwargs, error):
    with pytest.raises(error):
        search("block_into_bowl", goals, **kwargs)
