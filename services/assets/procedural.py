"""Procedural object meshes (trimesh): block, banana, peach, mug, cup. Meters, z up, each
mesh watertight with per-vertex colours; `parts` are the pieces decomposed separately."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

# Bump when any builder's output changes (cache keys include it).
PROCEDURAL_VERSION = 1

Rgb = tuple[int, int, int]


@dataclass(frozen=True)
class ProceduralMesh:
    """A built mesh: `parts` (watertight trimeshes with vertex colours) together form the
    object; each part is convex-decomposed on its own (a mug's handle apart from its body)."""

    parts: tuple  # tuple[trimesh.Trimesh, ...]

    def combined(self):
        import trimesh

        return trimesh.util.concatenate(list(self.parts))


def _paint(mesh, rgb: npt.ArrayLike) -> None:
    """Per-vertex colours: one (3,) colour or (V, 3) colours, 0..255."""
    rgb = np.asarray(rgb, dtype=np.float64)
    colors = np.broadcast_to(rgb, (len(mesh.vertices), 3))
    alpha = np.full((len(mesh.vertices), 1), 255.0)
    mesh.visual.vertex_colors = np.clip(np.hstack([colors, alpha]), 0, 255).astype(np.uint8)


def _outward(mesh):
    """Fix the winding so the volume is positive (trimesh's revolve depends on profile order)."""
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _tube(
    centres: npt.NDArray[np.float64],
    radii: npt.NDArray[np.float64],
    *,
    sides: int = 16,
    flatten: float = 1.0,
):
    """A capped tube along a planar (z = const) centreline: rings of `sides` vertices with
    per-ring radius; `flatten` scales the vertical semi-axis of each cross-section."""
    import trimesh

    tangents = np.gradient(centres, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    sideways = np.cross(tangents, up)
    sideways /= np.linalg.norm(sideways, axis=1, keepdims=True)
    phi = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    rings = (
        centres[:, None, :]
        + radii[:, None, None] * np.cos(phi)[None, :, None] * sideways[:, None, :]
        + (flatten * radii)[:, None, None] * np.sin(phi)[None, :, None] * up[None, None, :]
    )
    n = len(centres)
    vertices = np.vstack([rings.reshape(-1, 3), centres[0], centres[-1]])
    faces = []
    for i in range(n - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            c, d = a + sides, b + sides
            faces += [(a, c, b), (b, c, d)]
    start, end = n * sides, n * sides + 1
    for j in range(sides):
        faces.append((start, j, (j + 1) % sides))
        last = (n - 1) * sides
        faces.append((end, last + (j + 1) % sides, last + j))
    return _outward(trimesh.Trimesh(vertices, np.asarray(faces), process=True))


def block(edge_m: float = 0.04) -> ProceduralMesh:
    """A cube of `edge_m` meters (wooden-toy red)."""
    import trimesh

    mesh = trimesh.creation.box(extents=(edge_m, edge_m, edge_m))
    _paint(mesh, (200, 40, 40))
    return ProceduralMesh((mesh,))


def banana(length_m: float = 0.19, radius_m: float = 0.018) -> ProceduralMesh:
    """A curved, tapered tube lying flat: centreline an arc in the x-y plane of arc length
    `length_m`, cross-section radius peaking at `radius_m`, darker tips."""
    bend_radius = 0.85 * length_m
    span = length_m / bend_radius
    t = np.linspace(0.0, 1.0, 28)
    angle = (t - 0.5) * span
    centres = np.stack(
        [bend_radius * np.sin(angle), bend_radius * (1 - np.cos(angle)), np.zeros_like(t)], axis=1
    )
    # Fat middle, a stubby stem at t = 0 and a rounder blossom end at t = 1.
    profile = np.sin(np.pi * np.clip(t, 0.02, 0.98)) ** 0.55
    radii = radius_m * np.maximum(profile, np.where(t < 0.5, 0.22, 0.12))
    mesh = _tube(centres, radii, sides=14, flatten=0.9)
    along = _closest_parameter(mesh.vertices, centres, t)
    yellow, green, brown = (
        np.array([235, 200, 50]),
        np.array([150, 170, 60]),
        np.array([90, 60, 30]),
    )
    colors = yellow + (green - yellow) * np.clip((0.25 - along) / 0.25, 0, 1)[:, None] * 0.6
    tips = (along < 0.04) | (along > 0.96)
    colors[tips] = brown
    _paint(mesh, colors)
    return ProceduralMesh((mesh,))


def _closest_parameter(points, centres, t) -> npt.NDArray[np.float64]:
    d = np.linalg.norm(points[:, None, :] - centres[None, :, :], axis=2)
    return t[np.argmin(d, axis=1)]


def peach(
    radius_m: float = 0.035, squash: float = 0.9, crease_depth: float = 0.06
) -> ProceduralMesh:
    """A sphere squashed to `squash` of its height with a shallow crease running from the top
    to the bottom on the +x side, blushed red on that side."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius_m)
    v = mesh.vertices.copy()
    unit = v / radius_m
    # Crease: a narrow groove around the half-meridian y = 0, x > 0.
    groove = np.exp(-((unit[:, 1] / 0.12) ** 2)) * np.clip(unit[:, 0] * 3.0, 0.0, 1.0)
    v *= (1.0 - crease_depth * groove)[:, None]
    v[:, 2] *= squash
    mesh = trimesh.Trimesh(v, mesh.faces, process=True)
    orange, red = np.array([245, 170, 90]), np.array([205, 60, 50])
    blush = np.clip(0.5 + 0.5 * unit[:, 0] + 0.2 * unit[:, 2], 0, 1)[:, None]
    _paint(mesh, orange + (red - orange) * blush)
    return ProceduralMesh((_outward(mesh),))


def _revolved_shell(
    bottom_radius: float, top_radius: float, height: float, wall: float, floor: float, sections: int
):
    """An open-topped vessel: a solid floor `floor` thick and a wall `wall` thick whose outer
    radius goes linearly from `bottom_radius` to `top_radius`; watertight."""
    import trimesh

    inner_bottom = bottom_radius - wall + (top_radius - bottom_radius) * floor / height
    profile = np.array(
        [
            (0.0, 0.0),
            (bottom_radius, 0.0),
            (top_radius, height),
            (top_radius - wall, height),
            (inner_bottom, floor),
            (0.0, floor),
        ]
    )
    return _outward(trimesh.creation.revolve(profile, sections=sections))


def mug(radius_m: float = 0.04, height_m: float = 0.095, wall_m: float = 0.005) -> ProceduralMesh:
    """A cylindrical shell with a floor and a D-shaped handle on the +x side (white)."""
    body = _revolved_shell(radius_m, radius_m, height_m, wall_m, 0.008, 40)
    handle_radius = 0.3 * height_m
    tube_radius = 0.006
    angles = np.linspace(-math.pi / 2, math.pi / 2, 16)
    # Ends sink into the wall so the two parts overlap instead of touching at a seam.
    centre_x = radius_m - 0.5 * wall_m
    arc = np.stack(
        [
            centre_x + handle_radius * 0.8 * np.cos(angles),
            np.zeros_like(angles),
            height_m / 2 + handle_radius * np.sin(angles),
        ],
        axis=1,
    )
    handle = _swept_vertical_tube(arc, tube_radius)
    _paint(body, (236, 236, 230))
    _paint(handle, (236, 236, 230))
    return ProceduralMesh((body, handle))


def _swept_vertical_tube(centres: npt.NDArray[np.float64], radius: float, sides: int = 12):
    """A capped tube of constant `radius` along a centreline in the x-z plane."""
    import trimesh

    tangents = np.gradient(centres, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    y = np.array([0.0, 1.0, 0.0])
    normal = np.cross(tangents, y)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    phi = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    rings = centres[:, None, :] + radius * (
        np.cos(phi)[None, :, None] * normal[:, None, :] + np.sin(phi)[None, :, None] * y
    )
    n = len(centres)
    vertices = np.vstack([rings.reshape(-1, 3), centres[0], centres[-1]])
    faces = []
    for i in range(n - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            faces += [(a, a + sides, b), (b, a + sides, b + sides)]
    last = (n - 1) * sides
    for j in range(sides):
        faces.append((n * sides, j, (j + 1) % sides))
        faces.append((n * sides + 1, last + (j + 1) % sides, last + j))
    return _outward(trimesh.Trimesh(vertices, np.asarray(faces), process=True))


def cup(
    bottom_radius_m: float = 0.028, top_radius_m: float = 0.04, height_m: float = 0.10
) -> ProceduralMesh:
    """A tapered open cylinder (a drinking cup) with a thin wall and floor (light blue)."""
    body = _revolved_shell(bottom_radius_m, top_radius_m, height_m, 0.004, 0.006, 40)
    _paint(body, (120, 170, 220))
    return ProceduralMesh((body,))


BUILDERS: dict[str, Callable[[], ProceduralMesh]] = {
    "block": block,
    "banana": banana,
    "peach": peach,
    "mug": mug,
    "cup": cup,
}
