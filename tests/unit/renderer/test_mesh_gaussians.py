"""mesh_to_gaussians: textured and vertex-coloured meshes render with their own colours where
they project; sampling is deterministic, area-weighted and oriented to the surface."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from trimesh.visual import TextureVisuals

from services.renderer import Camera, mesh_to_gaussians, render
from services.renderer.gaussians import quaternion_to_matrix

FACE_COLOURS = np.array(
    [[220, 40, 40], [40, 200, 60], [40, 60, 220], [230, 210, 40], [200, 40, 200], [40, 210, 210]],
    dtype=np.uint8,
)  # one per box side, in the order of SIDES
SIDES = [  # (normal axis, sign)
    (0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0),
]  # fmt: skip
HALF = 0.1  # box half extent, meters


def textured_box() -> trimesh.Trimesh:
    """A 0.2 m cube with unshared vertices per side and UVs into a 3x2 colour atlas."""
    atlas = np.zeros((64, 96, 3), np.uint8)
    vertices, faces, uvs = [], [], []
    for side, (axis, sign) in enumerate(SIDES):
        cell_x, cell_y = side % 3, side // 3
        atlas[cell_y * 32 : (cell_y + 1) * 32, cell_x * 32 : (cell_x + 1) * 32] = FACE_COLOURS[side]
        u_axis, v_axis = [a for a in range(3) if a != axis]
        corners = []
        for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            p = np.zeros(3)
            p[axis], p[u_axis], p[v_axis] = sign * HALF, du * HALF, dv * HALF
            corners.append(p)
            # inset UVs so bilinear lookups never bleed into a neighbouring cell
            u = (cell_x + 0.5 + 0.35 * du) / 3.0
            v = 1.0 - (cell_y + 0.5 - 0.35 * dv) / 2.0
            uvs.append((u, v))
        base = len(vertices)
        vertices += corners
        tri = [(0, 1, 2), (0, 2, 3)]
        # wind each side so its normal points outwards
        normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        if normal[axis] * sign < 0:
            tri = [(0, 2, 1), (0, 3, 2)]
        faces += [(base + a, base + b, base + c) for a, b, c in tri]
    mesh = trimesh.Trimesh(np.array(vertices), np.array(faces), process=False)
    mesh.visual = TextureVisuals(uv=np.array(uvs), image=Image.fromarray(atlas))
    return mesh


def oblique_camera() -> Camera:
    return Camera.look_at(
        (0.45, 0.35, 0.55), (0.0, 0.0, 0.0), up=(0, 0, 1), width=96, height=72, fx=110
    )


def test_textured_box_renders_each_visible_side_in_its_texture_colour():
    mesh = textured_box()
    g = mesh_to_gaussians(mesh, spacing_m=0.004, seed=0)
    cam = oblique_camera()
    out = render(g, cam, backend="numba", background=(0.0, 0.0, 0.0))
    visible = [s for s, (axis, sign) in enumerate(SIDES) if sign * cam.position[axis] > HALF]
    assert sorted(visible) == [0, 2, 4]  # +x, +y, +z face this camera
    centres = np.array([np.eye(3)[axis] * sign * HALF for axis, sign in SIDES])
    uv, _ = cam.project(centres[visible])
    for side, (u, v) in zip(visible, np.rint(uv).astype(int), strict=True):
        patch = out.rgb[v - 1 : v + 2, u - 1 : u + 2]
        colour = patch.reshape(-1, 3).median(dim=0).values
        expected = torch.tensor(FACE_COLOURS[side] / 255.0, dtype=torch.float32)
        torch.testing.assert_close(colour, expected, atol=0.06, rtol=0)
        assert float(out.alpha[v, u]) > 0.98
    # outside the box's silhouette only the (black) background shows
    corners = np.array(
        [[x, y, z] for x in (-HALF, HALF) for y in (-HALF, HALF) for z in (-HALF, HALF)]
    )
    box_uv, _ = cam.project(corners)
    lo, hi = box_uv.min(axis=0), box_uv.max(axis=0)
    assert float(out.alpha[:, : int(lo[0]) - 3].max()) < 0.02
    assert float(out.alpha[:, int(hi[0]) + 4 :].max()) < 0.02


def test_vertex_colours_and_defaults():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    sphere.visual.vertex_colors = np.tile([51, 204, 77, 255], (len(sphere.vertices), 1))
    g = mesh_to_gaussians(sphere, count=3000, seed=1)
    cam = Camera.look_at((0, 0, -0.5), (0, 0, 0), up=(0, -1, 0), width=64, height=48, fx=80)
    out = render(g, cam, backend="numba")
    torch.testing.assert_close(out.rgb[24, 32], torch.tensor([0.2, 0.8, 0.3]), atol=0.03, rtol=0)
    plain = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    plain.visual = trimesh.visual.ColorVisuals(plain)
    grey = mesh_to_gaussians(plain, count=50, seed=0)
    colour = 0.5 + 0.28209479177387814 * grey.sh[:, 0]
    assert torch.allclose(colour, torch.full_like(colour, colour[0, 0].item()), atol=1e-5)


def test_sampling_is_deterministic_area_weighted_and_flat_on_the_surface():
    mesh = textured_box()
    a = mesh_to_gaussians(mesh, count=4000, seed=3)
    b = mesh_to_gaussians(mesh, count=4000, seed=np.random.default_rng(3))
    c = mesh_to_gaussians(mesh, count=4000, seed=4)
    assert all(torch.equal(x, y) for x, y in zip(a.tensors(), b.tensors(), strict=True))
    assert not torch.equal(a.means, c.means)
    # every sample lies on the surface, and each side (equal area) gets about 1/6
    assert float((a.means.abs().amax(dim=1) - HALF).abs().max()) < 1e-6
    side_of = a.means.abs().argmax(dim=1) * 2 + (
        a.means.gather(1, a.means.abs().argmax(1, keepdim=True))[:, 0] < 0
    )
    counts = torch.bincount(side_of, minlength=6).numpy()
    assert counts.min() > 4000 / 6 * 0.85 and counts.max() < 4000 / 6 * 1.15
    # the thin axis (local z) is the face normal, the disc is much thinner than wide
    local_z = quaternion_to_matrix(a.rotations)[:, :, 2]
    normal_axis = a.means.abs().argmax(dim=1)
    assert torch.all(local_z.abs().gather(1, normal_axis[:, None]) > 0.999)
    scales = torch.exp(a.log_scales)
    assert torch.all(scales[:, 2] < 0.2 * scales[:, 0])
    assert torch.sigmoid(a.opacity_logits).min() > 0.95


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "exactly one"),
        ({"spacing_m": 0.01, "count": 10}, "exactly one"),
        ({"spacing_m": -1.0}, "spacing_m"),
        ({"count": 0}, "count"),
        ({"count": 10, "opacity": 1.0}, "opacity"),
        ({"count": 10, "sh_degree": 4}, "sh_degree"),
    ],
)
def test_misuse_raises(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mesh_to_gaussians(textured_box(), **kwargs)
