"""Unit tests of the initial symbolic state (services/planner/taskspec/state.py): supports from
poses and extents (table, plate, another block, inside a bowl), HandEmpty and the type atoms,
Clear, on a block+bowl scene, a banana+peach+plate scene and the shipped examples."""

from __future__ import annotations

import json

import pytest

from services.core.scene import SceneDescription
from services.planner.taskspec import Atom, check_atom, initial_state
from tests.factories.paths import EXAMPLES
from tests.factories.scene import BOWL_SIZE, make_scene, with_object

PLATE = (0.22, 0.22, 0.027)


def atoms(scene: SceneDescription) -> set[str]:
    return {str(a) for a in initial_state(scene)}


def block(name: str, x: float, y: float, z: float) -> dict:
    return {
        "name": name,
        "asset": "block",
        "size_m": [0.04, 0.04, 0.04],
        "initial_pose": {"position": [x, y, z]},
    }


def fruit_scene(banana_on_plate: bool) -> SceneDescription:
    """A banana, a peach and a red plate on the table; the banana on the plate if asked."""
    banana_pose = (
        {"position": [0.5, -0.15, PLATE[2] + 0.0155], "orientation_wxyz": [0.9689, 0, 0, -0.2474]}
        if banana_on_plate
        else {"position": [0.4, 0.16, 0.0155], "orientation_wxyz": [0.9689, 0, 0, -0.2474]}
    )
    objects = [
        {
            "name": "banana",
            "asset": "banana",
            "size_m": [0.18, 0.048, 0.031],
            "initial_pose": banana_pose,
        },
        {
            "name": "peach",
            "asset": "peach",
            "size_m": [0.07, 0.07, 0.063],
            "initial_pose": {"position": [0.56, 0.18, 0.0315]},
        },
        {
            "name": "red_plate",
            "asset": "plate",
            "size_m": list(PLATE),
            "initial_pose": {"position": [0.5, -0.15, PLATE[2] / 2]},
        },
    ]
    return make_scene(objects=objects, instruction="put the fruits on the plate")


def test_block_and_bowl_scene():
    scene = make_scene()
    state = initial_state(scene)
    assert [str(a) for a in state] == [
        "On(blue_block, table)",
        "HandEmpty()",
        "Movable(blue_block)",
        "Surface(table)",
        "Container(red_bowl)",
        "Clear(blue_block)",
        "Clear(red_bowl)",
    ]
    for i, atom in enumerate(state):  # every derived atom passes the vocabulary check
        check_atom(atom, scene, path=f"state[{i}]")


def test_a_block_inside_the_bowl_is_in_it_not_on_the_table():
    objects = with_object(0, initial_pose={"position": [0.5, -0.15, 0.006 + 0.02]})
    state = atoms(make_scene(objects=objects))
    assert "In(blue_block, red_bowl)" in state
    assert "On(blue_block, table)" not in state
    assert "Clear(red_bowl)" not in state and "Clear(blue_block)" in state
    assert BOWL_SIZE[2] > 0.04  # the block sits below the rim


def test_banana_peach_plate_scene():
    state = atoms(fruit_scene(banana_on_plate=False))
    assert {"On(banana, table)", "On(peach, table)", "On(red_plate, table)"} <= state
    assert {"HandEmpty()", "Movable(banana)", "Movable(peach)", "Movable(red_plate)"} <= state
    assert {"Surface(table)", "Surface(red_plate)"} <= state
    assert {"Clear(banana)", "Clear(peach)", "Clear(red_plate)"} <= state
    assert not any(a.startswith(("In(", "Holding(", "Container(")) for a in state)


def test_a_banana_resting_on_the_plate_is_on_the_plate():
    state = atoms(fruit_scene(banana_on_plate=True))
    assert "On(banana, red_plate)" in state
    assert "On(banana, table)" not in state
    assert "Clear(red_plate)" not in state and "Clear(table)" not in state


def test_stacked_blocks_and_a_floating_one():
    objects = [
        block("a", 0.5, 0.0, 0.06),
        block("b", 0.5, 0.0, 0.02),
        block("c", 0.4, 0.2, 0.02),
        block("floating", 0.4, -0.2, 0.1),
    ]
    scene = make_scene(objects=objects)
    state = atoms(scene)
    assert {"On(a, b)", "On(b, table)", "On(c, table)"} <= state
    # Nothing within tolerance under it: assigned what it would fall onto.
    assert "On(floating, table)" in state
    assert "Clear(a)" in state and "Clear(b)" not in state
    assert initial_state(scene) == initial_state(scene)


@pytest.mark.parametrize(
    "example, supports",
    [
        ("block_into_bowl", {"On(blue_block, table)", "On(red_bowl, table)"}),
        ("fruit_packing", {"On(banana, table)", "On(peach, table)", "On(red_plate, table)"}),
    ],
)
def test_shipped_examples(example, supports):
    scene = SceneDescription.model_validate(
        json.loads((EXAMPLES / example / "scene.json").read_text())
    )
    state = initial_state(scene)
    assert {str(a) for a in state if a.predicate in ("On", "In")} == supports
    assert Atom("HandEmpty", ()) in state
