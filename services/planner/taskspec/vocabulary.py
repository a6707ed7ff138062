"""The fixed predicate vocabulary: each predicate's name, typed arguments, description and
evaluation function over a WorldView (object poses and extents, robot base frame, meters).
The translator only selects and instantiates these; it never supplies semantics."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.scene import SceneDescription

Array = npt.NDArray[np.float64]
ArgType = Literal["movable", "surface", "container", "support", "any"]
ARG_TYPES: tuple[ArgType, ...] = ("movable", "surface", "container", "support", "any")
# "support" is derived, never listed by object_types: a body something can be put on (a
# surface, a container, or a movable object to stack onto), so not a fixed lamp or wall.
SUPPORT_KINDS: frozenset[ArgType] = frozenset({"surface", "container", "movable"})

# Words (in an object's category, asset or name) that make it a surface or a container.
# Plates and trays are dishes: things rest on them, a little below their rim.
SURFACE_WORDS = ("plate", "tray", "board", "table", "shelf", "platform", "saucer", "mat")
CONTAINER_WORDS = ("container", "bowl", "cup", "mug", "basket", "bin", "box", "pot", "jar")


@dataclass(frozen=True)
class Tolerances:
    """Geometric tolerances of the predicates.

    xy_tolerance_m: On/In accept a centre this far (per axis) from a small support's centre
      even when its footprint, shrunk by footprint_margin_m, is smaller than that.
    footprint_margin_m: how far inside the support's top footprint the centre must be.
    z_tolerance_m: On: |x's bottom - y's top|; In: how far below the container's bottom.
    near_distance_m: Near: largest gap between the two bounding boxes.
    upright_angle_deg: Upright: largest tilt of the object's z axis from vertical.
    lift_clearance_m: Holding: the held object's bottom must be this far above what is
      beneath it."""

    xy_tolerance_m: float = 0.02
    footprint_margin_m: float = 0.005
    z_tolerance_m: float = 0.015
    near_distance_m: float = 0.05
    upright_angle_deg: float = 15.0
    lift_clearance_m: float = 0.005

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"Tolerances.{name} must be a finite number >= 0 (got {value!r})")
        if self.upright_angle_deg > 180:
            raise ValueError("Tolerances.upright_angle_deg must be <= 180")


@dataclass(frozen=True)
class BodyState:
    """One body's pose (position (3,) m, orientation (4,) wxyz, robot base frame) and its
    extents size_m (3,) along its own axes; the pose is the centre of the extents box.
    rounded: the body is closer to an ellipsoid than a box (fruit), so a tilted one does not
    reach as low as its box's corner would."""

    position: Array
    orientation_wxyz: Array
    size_m: Array
    rounded: bool = False

    def aabb(self) -> tuple[Array, Array]:
        """World-frame axis-aligned box (lower (3,), upper (3,)) of the rotated extents (of
        the inscribed ellipsoid when rounded)."""
        w, x, y, z = self.orientation_wxyz
        rot = Rotation.from_quat([x, y, z, w]).as_matrix()
        semi = np.asarray(self.size_m, dtype=np.float64) / 2
        half = np.sqrt(((rot * semi) ** 2).sum(axis=1)) if self.rounded else np.abs(rot) @ semi
        centre = np.asarray(self.position, dtype=np.float64)
        return centre - half, centre + half

    def tilt_deg(self) -> float:
        """Angle (degrees) between the body's z axis and the world's z axis."""
        w, x, y, z = self.orientation_wxyz
        axis_z = Rotation.from_quat([x, y, z, w]).as_matrix()[:, 2]
        return math.degrees(math.acos(float(np.clip(axis_z[2], -1.0, 1.0))))


def body(
    position, size_m, orientation_wxyz=(1.0, 0.0, 0.0, 0.0), *, rounded: bool = False
) -> BodyState:
    """A BodyState from plain sequences (meters, wxyz)."""
    return BodyState(
        np.asarray(position, dtype=np.float64),
        np.asarray(orientation_wxyz, dtype=np.float64),
        np.asarray(size_m, dtype=np.float64),
        rounded,
    )


ROUNDED_CATEGORIES = frozenset({"fruit", "ball", "sphere"})


def is_rounded(obj) -> bool:
    """Scene objects whose shape is closer to an ellipsoid than to their extents box."""
    return obj.category in ROUNDED_CATEGORIES


@dataclass(frozen=True)
class WorldView:
    """A plain snapshot the predicates evaluate on (robot base frame, meters).

    bodies: every scene object and the support (by name) with pose and extents.
    support: the support's name. types: object_types() of the scene.
    tcp_position: (3,) tool-centre point, None where no robot state is known.
    gripper_opening: 1 open .. 0 closed. finger_contacts: objects pinched between the
    fingers (touched by hand links from opposite sides). attached: objects rigidly attached
    to the hand (a simulator that grasps by attachment)."""

    bodies: Mapping[str, BodyState]
    support: str
    types: Mapping[str, frozenset[ArgType]]
    tcp_position: Array | None = None
    gripper_opening: float = 1.0
    finger_contacts: frozenset[str] = frozenset()
    attached: frozenset[str] = frozenset()

    @staticmethod
    def from_scene(scene: SceneDescription) -> WorldView:
        """The scene at its initial poses, hand open and empty, no TCP."""
        bodies = {scene.support.name: support_body(scene)}
        for obj in scene.objects:
            pose = obj.initial_pose
            bodies[obj.name] = body(
                pose.position, obj.size_m, pose.orientation_wxyz, rounded=is_rounded(obj)
            )
        return WorldView(bodies=bodies, support=scene.support.name, types=object_types(scene))

    def bottom(self, name: str) -> float:
        return float(self.bodies[name].aabb()[0][2])

    def top(self, name: str) -> float:
        return float(self.bodies[name].aabb()[1][2])

    def grasped(self, name: str) -> bool:
        return name in self.finger_contacts or name in self.attached


def support_body(scene: SceneDescription) -> BodyState:
    """The support box as a BodyState (its top face at support.top_z)."""
    s = scene.support
    return body((*s.center_xy, s.top_z - s.size_m[2] / 2), s.size_m)


def object_types(scene: SceneDescription) -> dict[str, frozenset[ArgType]]:
    """Argument types of every nameable body: the support is a surface; plates, trays (any
    SURFACE_WORDS among the words of category, asset or name) are surfaces; bowls, cups, mugs
    (CONTAINER_WORDS) are containers; movable objects are "movable"; everything is "any"."""
    types: dict[str, frozenset[ArgType]] = {scene.support.name: frozenset({"surface", "any"})}
    for obj in scene.objects:
        words = set(re.split(r"[^a-z]+", f"{obj.category} {obj.asset} {obj.name}".lower()))
        words |= {w[:-1] for w in words if w.endswith("s")}  # "plates", "cups"
        kinds: set[ArgType] = {"any"}
        if obj.movable:
            kinds.add("movable")
        if words & set(CONTAINER_WORDS):
            kinds.add("container")
        elif words & set(SURFACE_WORDS):
            kinds.add("surface")
        types[obj.name] = frozenset(kinds)
    return types


def has_arg_type(kinds: frozenset[ArgType] | set[ArgType], wanted: ArgType) -> bool:
    """Whether a body of object_types() `kinds` may stand for an argument of type `wanted`."""
    if wanted == "support":
        return bool(set(kinds) & SUPPORT_KINDS)
    return wanted in kinds


def describe_kinds(kinds: frozenset[ArgType] | set[ArgType]) -> str:
    """The types of a body for a message: "movable, surface", or "fixed, no type"."""
    named = sorted(set(kinds) - {"any"})
    return ", ".join(named) if named else "fixed, no type"


# --- geometry -------------------------------------------------------------------------------


def _centred_over(view: WorldView, x: str, y: str, tol: Tolerances) -> bool:
    """x's centre within y's top footprint shrunk by the margin (per axis, never tighter
    than xy_tolerance_m around y's centre)."""
    lo, hi = view.bodies[y].aabb()
    centre_y = (lo[:2] + hi[:2]) / 2
    allowed = np.maximum((hi[:2] - lo[:2]) / 2 - tol.footprint_margin_m, tol.xy_tolerance_m)
    offset = np.abs(np.asarray(view.bodies[x].position[:2]) - centre_y)
    return bool(np.all(offset <= allowed))


def _footprint_contains(view: WorldView, y: str, xy: Array) -> bool:
    lo, hi = view.bodies[y].aabb()
    return bool(np.all(xy >= lo[:2]) and np.all(xy <= hi[:2]))


def resting_height(view: WorldView, x: str, tol: Tolerances) -> float:
    """Height (m) of the highest top beneath x's centre (x's bottom may be up to
    z_tolerance_m below it): what x rests on, or would fall onto."""
    xy = np.asarray(view.bodies[x].position[:2])
    bottom = view.bottom(x)
    tops = [
        view.top(b)
        for b in view.bodies
        if b != x and _footprint_contains(view, b, xy) and view.top(b) <= bottom + tol.z_tolerance_m
    ]
    return max(tops, default=-math.inf)


def _in(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    x, y = args
    if x == y or not _centred_over(view, x, y, tol):
        return False
    bottom = view.bottom(x)
    return view.bottom(y) - tol.z_tolerance_m <= bottom <= view.top(y)


def _on(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    x, y = args
    if x == y or not _centred_over(view, x, y, tol):
        return False
    bottom, top = view.bottom(x), view.top(y)
    # A surface (plate, tray) is a dish: what rests on it sits below its rim.
    lowest = view.bottom(y) if "surface" in view.types.get(y, ()) else top - tol.z_tolerance_m
    if not lowest <= bottom <= top + tol.z_tolerance_m:
        return False
    # Directly on y: no third body between them under x's centre (a block in a bowl on the
    # table is not On the table).
    xy = np.asarray(view.bodies[x].position[:2])
    for b in view.bodies:
        if b in (x, y) or not _footprint_contains(view, b, xy):
            continue
        if top - tol.z_tolerance_m <= view.bottom(b) < bottom and view.top(b) > top:
            return False
    return True


def _holding(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    (x,) = args
    if not view.grasped(x):
        return False
    return view.bottom(x) > resting_height(view, x, tol) + tol.lift_clearance_m


def _hand_empty(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    return not view.finger_contacts and not view.attached


def _clear(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    (x,) = args
    return not any(_on(view, (b, x), tol) or _in(view, (b, x), tol) for b in view.bodies if b != x)


def box_gap(a: BodyState, b: BodyState) -> float:
    """Euclidean distance (m) between two bodies' world-frame bounding boxes (0 overlapping)."""
    lo_a, hi_a = a.aabb()
    lo_b, hi_b = b.aabb()
    gap = np.maximum(0.0, np.maximum(lo_a - hi_b, lo_b - hi_a))
    return float(np.linalg.norm(gap))


def _near(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    x, y = args
    return x != y and box_gap(view.bodies[x], view.bodies[y]) <= tol.near_distance_m


def _upright(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
    (x,) = args
    return view.bodies[x].tilt_deg() <= tol.upright_angle_deg


def _has_type(kind: ArgType) -> Callable[[WorldView, tuple[str, ...], Tolerances], bool]:
    def evaluate(view: WorldView, args: tuple[str, ...], tol: Tolerances) -> bool:
        return kind in view.types.get(args[0], ())

    return evaluate


# --- the vocabulary -------------------------------------------------------------------------


@dataclass(frozen=True)
class Predicate:
    """A declared predicate: name, typed arguments, what it means, how it is evaluated."""

    name: str
    arg_types: tuple[ArgType, ...]
    description: str
    evaluate: Callable[[WorldView, tuple[str, ...], Tolerances], bool] = field(repr=False)

    @property
    def arity(self) -> int:
        return len(self.arg_types)

    def signature(self) -> str:
        return f"{self.name}({', '.join(self.arg_types)})"


_PREDICATES = [
    Predicate(
        "On",
        ("movable", "support"),
        "x rests on y: x's centre over y's top footprint and x's bottom at y's top height "
        "(within z tolerance; down to y's bottom for dish-like surfaces), nothing between; "
        "y is a surface, a container or a movable object (support)",
        _on,
    ),
    Predicate(
        "In",
        ("movable", "container"),
        "x is inside container y: x's centre over y's footprint, x's bottom between y's "
        "bottom and y's top",
        _in,
    ),
    Predicate(
        "Holding",
        ("movable",),
        "the gripper holds x: pinched by both fingers (or attached) and lifted off what is "
        "beneath it",
        _holding,
    ),
    Predicate("HandEmpty", (), "the gripper holds nothing", _hand_empty),
    Predicate("Clear", ("any",), "nothing rests on or in x", _clear),
    Predicate(
        "Near", ("any", "any"), "x's and y's bounding boxes are within the near distance", _near
    ),
    Predicate("Upright", ("any",), "x's z axis is within the upright angle of vertical", _upright),
    Predicate("Movable", ("any",), "x can be picked up or pushed", _has_type("movable")),
    Predicate("Surface", ("any",), "things can be placed on x", _has_type("surface")),
    Predicate("Container", ("any",), "things can be placed inside x", _has_type("container")),
]
VOCABULARY: dict[str, Predicate] = {pred.name: pred for pred in _PREDICATES}


def evaluate_atom(atom, view: WorldView, tolerances: Tolerances | None = None) -> bool:
    """Whether a (checked) Atom holds in `view`."""
    return VOCABULARY[atom.predicate].evaluate(view, tuple(atom.args), tolerances or Tolerances())


__all__ = [
    "ARG_TYPES",
    "SUPPORT_KINDS",
    "VOCABULARY",
    "ArgType",
    "BodyState",
    "Predicate",
    "Tolerances",
    "WorldView",
    "body",
    "box_gap",
    "describe_kinds",
    "evaluate_atom",
    "has_arg_type",
    "object_types",
    "resting_height",
    "support_body",
]
