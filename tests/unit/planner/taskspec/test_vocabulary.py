"""Unit tests of the task-specification vocabulary and atoms (services/planner/taskspec/
vocabulary.py, atoms.py): the atom grammar, checks against a scene with paths, argument types
from the scene, and every predicate just inside and just outside its tolerances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planner.taskspec import (
    VOCABULARY,
    Atom,
    TaskSpecError,
    Tolerances,
    WorldView,
    check_atom,
    evaluate_atom,
    object_types,
)
from services.planner.taskspec.vocabulary import body, box_gap
from tests.factories.scene import make_scene

TOL = Tolerances()
EPS = 1e-4
BLOCK = (0.04, 0.04, 0.04)
BOWL = (0.16, 0.16, 0.06)
PLATE = (0.22, 0.22, 0.027)
TYPES = {
    "table": frozenset({"surface", "any"}),
    "a": frozenset({"movable", "any"}),
    "b": frozenset({"movable", "any"}),
    "bowl": frozenset({"container", "any"}),
    "plate": frozenset({"surface", "movable", "any"}),
}


def make_view(*, finger_contacts=(), attached=(), **bodies) -> WorldView:
    """A view over the table (top at z = 0) and the given bodies (name=BodyState)."""
    all_bodies = {"table": body((0.45, 0.0, -0.025), (1.2, 1.6, 0.05)), **bodies}
    return WorldView(
        bodies=all_bodies,
        support="table",
        types={name: TYPES[name] for name in all_bodies},
        tcp_position=np.zeros(3),
        finger_contacts=frozenset(finger_contacts),
        attached=frozenset(attached),
    )


def holds(text: str, view: WorldView, tol: Tolerances = TOL) -> bool:
    return evaluate_atom(Atom.parse(text), view, tol)


def yaw(deg: float) -> tuple[float, float, float, float]:
    half = math.radians(deg) / 2
    return (math.cos(half), 0.0, 0.0, math.sin(half))


def roll(deg: float) -> tuple[float, float, float, float]:
    half = math.radians(deg) / 2
    return (math.cos(half), math.sin(half), 0.0, 0.0)


# --- the atom grammar ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("On(banana, red_plate)", Atom("On", ("banana", "red_plate"))),
        ("  On (banana ,red_plate )  ", Atom("On", ("banana", "red_plate"))),
        ("HandEmpty()", Atom("HandEmpty", ())),
        ("HandEmpty( )", Atom("HandEmpty", ())),
        ("Holding(_cup-2)", Atom("Holding", ("_cup-2",))),
    ],
)
def test_atoms_parse_with_any_whitespace(text, expected):
    atom = Atom.parse(text)
    assert atom == expected
    assert Atom.parse(str(atom)) == atom


def test_atom_prints_as_the_paper_writes_it():
    assert str(Atom("On", ("banana", "red_plate"))) == "On(banana, red_plate)"
    assert str(Atom("HandEmpty", ())) == "HandEmpty()"


@pytest.mark.parametrize(
    "text, reason",
    [
        ("On banana, plate", "parentheses"),
        ("On(banana, plate", "parentheses"),
        ("On(banana, plate) and more", "parentheses"),
        ("2On(a, b)", "not an identifier"),
        ("On(a,, b)", "argument 1 is empty"),
        ("On(a, )", "argument 1 is empty"),
        ("On(a b)", "'a b' is not an identifier"),
        ("On(a, 3b)", "'3b' is not an identifier"),
        ("On(a, On(b, c))", "not an identifier"),
        ("", "parentheses"),
    ],
)
def test_malformed_atoms_fail_closed_with_the_reason(text, reason):
    with pytest.raises(TaskSpecError) as exc:
        Atom.parse(text, path="goals[3]")
    assert reason in exc.value.message
    assert exc.value.errors == [{"path": "goals[3]", "message": exc.value.errors[0]["message"]}]


def test_non_string_atoms_are_refused():
    with pytest.raises(TaskSpecError, match="must be a string"):
        Atom.parse(["On", "a", "b"])


# --- checking against the scene ------------------------------------------------------------------


def test_object_types_come_from_the_scene():
    types = object_types(make_scene())
    assert types["table"] == {"surface", "any"}
    assert types["blue_block"] == {"movable", "any"}
    assert types["red_bowl"] == {"container", "any"}  # not movable in this scene


def test_object_types_match_whole_words_only():
    objects = [
        {
            "name": "tomato",
            "asset": "peach",
            "size_m": [0.06, 0.06, 0.06],
            "initial_pose": {"position": [0.5, 0.1, 0.03]},
        },
        {
            "name": "dinner_plates",
            "asset": "plate",
            "size_m": list(PLATE),
            "initial_pose": {"position": [0.5, -0.15, PLATE[2] / 2]},
        },
    ]
    types = object_types(make_scene(objects=objects))
    assert types["tomato"] == {"movable", "any"}  # "mat" is not a word of "tomato"
    assert types["dinner_plates"] == {"movable", "surface", "any"}


@pytest.mark.parametrize(
    "text",
    [
        "On(blue_block, table)",
        "In(blue_block, red_bowl)",
        "On(blue_block, red_bowl)",
        "HandEmpty()",
        "Clear(table)",
        "Near(red_bowl, blue_block)",
        "Surface(table)",
    ],
)
def test_well_formed_atoms_pass_the_scene_check(text):
    check_atom(Atom.parse(text), make_scene())


@pytest.mark.parametrize(
    "text, path, message",
    [
        ("Inside(blue_block, red_bowl)", "goal", "unknown predicate 'Inside'"),
        ("On(blue_block)", "goal", "takes 2 argument(s)"),
        ("HandEmpty(blue_block)", "goal", "takes 0 argument(s)"),
        ("On(green_block, table)", "goal.args[0]", "unknown object 'green_block'"),
        ("In(blue_block, table)", "goal.args[1]", "must be container; 'table' is surface"),
        ("On(red_bowl, table)", "goal.args[0]", "must be movable; 'red_bowl' is container"),
        ("Holding(table)", "goal.args[0]", "must be movable"),
        ("Near(blue_block, blue_block)", "goal", "distinct"),
    ],
)
def test_atoms_that_do_not_fit_the_scene_fail_closed_with_a_path(text, path, message):
    with pytest.raises(TaskSpecError) as exc:
        check_atom(Atom.parse(text), make_scene(), path="goal")
    assert exc.value.errors[0]["path"] == path
    assert message in exc.value.message


def test_vocabulary_declares_names_arities_and_types():
    expected = {
        "On": ("movable", "support"),
        "In": ("movable", "container"),
        "Holding": ("movable",),
        "HandEmpty": (),
        "Clear": ("any",),
        "Near": ("any", "any"),
        "Upright": ("any",),
        "Movable": ("any",),
        "Surface": ("any",),
        "Container": ("any",),
    }
    assert {name: p.arg_types for name, p in VOCABULARY.items()} == expected
    assert all(p.description for p in VOCABULARY.values())


@pytest.mark.parametrize("field", ["z_tolerance_m", "near_distance_m", "upright_angle_deg"])
def test_tolerances_refuse_negative_values(field):
    with pytest.raises(ValueError, match=field):
        Tolerances(**{field: -0.01})
    with pytest.raises(ValueError):
        Tolerances(upright_angle_deg=200)


# --- On ------------------------------------------------------------------------------------------


def stacked(bottom_z: float, dx: float = 0.0, y_size=BLOCK, y_kind="b", **kw) -> WorldView:
    """Block a with its bottom at bottom_z, dx off the centre of y (top at y_size[2])."""
    y = body((0.5, 0.0, y_size[2] / 2), y_size)
    return make_view(a=body((0.5 + dx, 0.0, bottom_z + BLOCK[2] / 2), BLOCK), **{y_kind: y}, **kw)


@pytest.mark.parametrize(
    "dz, expected",
    [
        (0.0, True),
        (TOL.z_tolerance_m - EPS, True),
        (TOL.z_tolerance_m + EPS, False),
        (-TOL.z_tolerance_m + EPS, True),
        (-TOL.z_tolerance_m - EPS, False),
    ],
)
def test_on_needs_the_bottom_at_the_supports_top(dz, expected):
    assert holds("On(a, b)", stacked(BLOCK[2] + dz)) is expected


@pytest.mark.parametrize(
    "dx, expected",
    # A 4 cm block: its footprint shrunk by the margin is smaller than xy_tolerance_m.
    [(TOL.xy_tolerance_m - EPS, True), (TOL.xy_tolerance_m + EPS, False)],
)
def test_on_a_small_support_needs_the_centre_within_the_xy_tolerance(dx, expected):
    assert holds("On(a, b)", stacked(BLOCK[2], dx)) is expected


@pytest.mark.parametrize(
    "dx, expected",
    [(0.11 - TOL.footprint_margin_m - EPS, True), (0.11 - TOL.footprint_margin_m + EPS, False)],
)
def test_on_a_plate_needs_the_centre_inside_the_shrunk_footprint(dx, expected):
    view = stacked(PLATE[2], dx, y_size=PLATE, y_kind="plate")
    assert holds("On(a, plate)", view) is expected


@pytest.mark.parametrize("bottom, expected", [(EPS, True), (PLATE[2] / 2, True), (-EPS, False)])
def test_on_a_dish_accepts_a_bottom_below_the_rim_but_not_below_the_dish(bottom, expected):
    view = stacked(bottom, y_size=PLATE, y_kind="plate")
    assert holds("On(a, plate)", view) is expected


def test_on_uses_the_world_aabb_of_rotated_extents():
    bar = (0.30, 0.04, 0.02)
    a_at = body((0.5, 0.1, bar[2] + BLOCK[2] / 2), BLOCK)
    along_x = make_view(a=a_at, b=body((0.5, 0.0, bar[2] / 2), bar))
    along_y = make_view(a=a_at, b=body((0.5, 0.0, bar[2] / 2), bar, yaw(90)))
    assert not holds("On(a, b)", along_x)
    assert holds("On(a, b)", along_y)
    # A block rolled 90 degrees about x stands on its side: its height is its y extent.
    tall = (0.04, 0.10, 0.02)
    lying = make_view(a=body((0.5, 0.0, 0.01), tall))
    standing = make_view(a=body((0.5, 0.0, 0.05), tall, roll(90)))
    assert holds("On(a, table)", lying) and holds("On(a, table)", standing)
    assert not holds("On(a, table)", make_view(a=body((0.5, 0.0, 0.05), tall)))


def test_on_means_directly_on_nothing_between():
    bowl = body((0.5, 0.0, BOWL[2] / 2), BOWL)
    view = make_view(a=body((0.5, 0.0, 0.005 + BLOCK[2] / 2), BLOCK), bowl=bowl)
    assert holds("In(a, bowl)", view)
    assert not holds("On(a, table)", view)
    assert holds("On(bowl, table)", view)  # evaluation is geometry; check_atom checks types


# --- In ------------------------------------------------------------------------------------------


def in_bowl(bottom_z: float, dx: float = 0.0) -> WorldView:
    bowl = body((0.5, 0.0, BOWL[2] / 2), BOWL)
    return make_view(a=body((0.5 + dx, 0.0, bottom_z + BLOCK[2] / 2), BLOCK), bowl=bowl)


@pytest.mark.parametrize(
    "bottom, expected",
    [
        (0.005, True),
        (BOWL[2] - EPS, True),
        (BOWL[2] + EPS, False),
        (-TOL.z_tolerance_m + EPS, True),
        (-TOL.z_tolerance_m - EPS, False),
    ],
)
def test_in_needs_the_bottom_between_the_containers_bottom_and_top(bottom, expected):
    assert holds("In(a, bowl)", in_bowl(bottom)) is expected


@pytest.mark.parametrize(
    "dx, expected",
    [(0.08 - TOL.footprint_margin_m - EPS, True), (0.08 - TOL.footprint_margin_m + EPS, False)],
)
def test_in_needs_the_centre_inside_the_containers_footprint(dx, expected):
    assert holds("In(a, bowl)", in_bowl(0.005, dx)) is expected


# --- Holding, HandEmpty, Clear ------------------------------------------------------------------


@pytest.mark.parametrize(
    "lift, contacts, expected",
    [
        (TOL.lift_clearance_m + EPS, ("a",), True),
        (TOL.lift_clearance_m - EPS, ("a",), False),
        (0.05, (), False),
        (0.05, ("b",), False),
    ],
)
def test_holding_needs_the_pinch_and_the_lift(lift, contacts, expected):
    view = make_view(a=body((0.5, 0.0, lift + BLOCK[2] / 2), BLOCK), finger_contacts=contacts)
    assert holds("Holding(a)", view) is expected


def test_holding_an_attached_object_counts_and_the_lift_is_over_what_is_beneath():
    # a held 1 mm above b (which rests on the table): not lifted off b yet.
    b = body((0.5, 0.0, BLOCK[2] / 2), BLOCK)
    a = body((0.5, 0.0, BLOCK[2] + 0.001 + BLOCK[2] / 2), BLOCK)
    assert not holds("Holding(a)", make_view(a=a, b=b, attached=("a",)))
    a_high = body((0.5, 0.0, BLOCK[2] + 0.02 + BLOCK[2] / 2), BLOCK)
    assert holds("Holding(a)", make_view(a=a_high, b=b, attached=("a",)))


def test_hand_empty_unless_something_is_pinched_or_attached():
    a = body((0.5, 0.0, BLOCK[2] / 2), BLOCK)
    assert holds("HandEmpty()", make_view(a=a))
    assert not holds("HandEmpty()", make_view(a=a, finger_contacts=("a",)))
    assert not holds("HandEmpty()", make_view(a=a, attached=("a",)))


def test_clear_unless_something_rests_on_or_in_it():
    view = stacked(BLOCK[2])
    assert holds("Clear(a)", view)
    assert not holds("Clear(b)", view)
    assert not holds("Clear(bowl)", in_bowl(0.005))
    assert holds("Clear(bowl)", in_bowl(BOWL[2] + 0.05))


# --- Near, Upright, types ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "gap, expected", [(TOL.near_distance_m - EPS, True), (TOL.near_distance_m + EPS, False)]
)
def test_near_compares_the_gap_between_bounding_boxes(gap, expected):
    a = body((0.5, 0.0, 0.02), BLOCK)
    b = body((0.5 + BLOCK[0] + gap, 0.0, 0.02), BLOCK)
    assert box_gap(a, b) == pytest.approx(gap)
    assert holds("Near(a, b)", make_view(a=a, b=b)) is expected


@pytest.mark.parametrize(
    "tilt, expected",
    [
        (0.0, True),
        (TOL.upright_angle_deg - 0.1, True),
        (TOL.upright_angle_deg + 0.1, False),
        (180.0, False),
    ],
)
def test_upright_limits_the_tilt(tilt, expected):
    view = make_view(a=body((0.5, 0.0, 0.02), BLOCK, roll(tilt)))
    assert holds("Upright(a)", view) is expected
    # Yaw is not tilt.
    assert holds("Upright(a)", make_view(a=body((0.5, 0.0, 0.02), BLOCK, yaw(170))))


def test_type_predicates_read_the_scene_types():
    view = make_view(a=body((0.5, 0.0, 0.02), BLOCK), bowl=body((0.5, 0.3, 0.03), BOWL))
    assert holds("Movable(a)", view) and not holds("Movable(bowl)", view)
    assert holds("Surface(table)", view) and not holds("Surface(a)", view)
    assert holds("Container(bowl)", view) and not holds("Container(table)", view)


def test_the_scene_view_has_its_initial_poses():
    scene = make_scene()
    view = WorldView.from_scene(scene)
    assert set(view.bodies) == {"table", "blue_block", "red_bowl"}
    assert view.top("table") == pytest.approx(scene.support.top_z)
    assert holds("On(blue_block, table)", view)
    assert holds("HandEmpty()", view)


def test_a_tilted_round_body_reaches_only_as_low_as_its_ellipsoid():
    from scipy.spatial.transform import Rotation

    from services.planner.taskspec.vocabulary import body as make_body

    x, y, z, w = Rotation.from_euler("x", 30, degrees=True).as_quat()
    size = (0.07, 0.07, 0.063)
    box = make_body((0.0, 0.0, 0.05), size, (w, x, y, z))
    fruit = make_body((0.0, 0.0, 0.05), size, (w, x, y, z), rounded=True)
    # A sphere-like fruit's lowest point stays about one radius below its centre when tilted;
    # the box corner would reach ~1.5 cm lower and read as sunk into its support.
    assert fruit.aabb()[0][2] == pytest.approx(0.05 - 0.0324, abs=5e-4)
    assert box.aabb()[0][2] < fruit.aabb()[0][2] - 0.01
