"""The initial symbolic state, derived from the scene alone (never from the translator):
each movable object's support from initial poses and extents, HandEmpty, the type atoms
(Movable, Surface, Container) and Clear for every body nothing rests on or in."""

from __future__ import annotations

import numpy as np

from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom
from services.planner.taskspec.vocabulary import VOCABULARY, Tolerances, WorldView


def support_of(view: WorldView, x: str, tol: Tolerances) -> Atom:
    """What movable x rests on: In(x, c) for a container c holding it, else On(x, y) for the
    body y it sits on (the highest such), else On(x, y) for the body with the highest top
    beneath x's centre (what it would fall onto), else On(x, support)."""
    others = [b for b in view.bodies if b != x]
    inside = [
        c
        for c in others
        if "container" in view.types[c] and VOCABULARY["In"].evaluate(view, (x, c), tol)
    ]
    if inside:
        # Nested containers: the innermost is the one with the highest bottom.
        return Atom("In", (x, max(inside, key=view.bottom)))
    on = [y for y in others if VOCABULARY["On"].evaluate(view, (x, y), tol)]
    if on:
        return Atom("On", (x, max(on, key=view.top)))
    xy = np.asarray(view.bodies[x].position[:2])
    bottom = view.bottom(x)
    beneath = []
    for y in others:
        lo, hi = view.bodies[y].aabb()
        if np.all(xy >= lo[:2]) and np.all(xy <= hi[:2]) and hi[2] <= bottom + tol.z_tolerance_m:
            beneath.append(y)
    if beneath:
        return Atom("On", (x, max(beneath, key=view.top)))
    return Atom("On", (x, view.support))


def initial_state(scene: SceneDescription, tolerances: Tolerances | None = None) -> list[Atom]:
    """The atoms true at the scene's initial poses, in a fixed order: one On/In support atom
    per movable object (scene order), HandEmpty(), Movable(x), Surface(s), Container(c),
    then Clear(b) for each body (support first, then objects) nothing rests on or in."""
    tol = tolerances or Tolerances()
    view = WorldView.from_scene(scene)
    movable = [o.name for o in scene.objects if "movable" in view.types[o.name]]
    supports = [support_of(view, x, tol) for x in movable]
    bodies = list(view.bodies)  # the support first, then scene order
    atoms = [*supports, Atom("HandEmpty", ())]
    atoms += [Atom("Movable", (x,)) for x in movable]
    for kind, predicate in (("surface", "Surface"), ("container", "Container")):
        atoms += [Atom(predicate, (b,)) for b in bodies if kind in view.types[b]]
    occupied = {atom.args[1] for atom in supports}
    atoms += [Atom("Clear", (b,)) for b in bodies if b not in occupied]
    return atoms


__all__ = ["initial_state", "support_of"]
