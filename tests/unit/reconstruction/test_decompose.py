"""Asset decomposition (services/reconstruction/decompose.py) on a synthetic reconstruction with
no SfM: the xArm7 sampled at its capture joints + a table slab + clutter, moved into a fake SfM
frame by a known similarity. Checks the baked alignment, the robot-free background, link
splats re-posed by FK at a new configuration, the mesh fallback and the saved assets."""

from __future__ import annotations

import json
import math
from functools import cache

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from services.core.geometry import Sim3
from services.core.manifest import parse_manifest
from services.reconstruction.decompose import (
    LABEL_BACKGROUND,
    LABEL_IN_OBJECT,
    LABEL_NEAR_ROBOT,
    LABEL_OUTLIER,
    DecomposeParams,
    bake_alignment,
    decompose_scene,
    load_decomposition,
    save_decomposition,
)
from services.renderer import Camera, GaussianSet, concat_gaussians, subset, transform_gaussians
from services.renderer.compose import (
    FrameComposer,
    RobotRig,
    SceneSplats,
    robot_rig_from_meshes,
    support_gaussians,
)
from services.robots import get_robot, robot_link_meshes
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES

pytest.importorskip("open3d")

EXAMPLE = EXAMPLES / "block_into_bowl"
# Where the fake SfM frame sits: an arbitrary similarity away from the robot base frame.
SFM_FROM_BASE = Sim3(
    2.7, Rotation.from_rotvec([0.3, -1.2, 2.1]).as_matrix(), np.array([1.5, -4.0, 0.8])
)
NEW_Q_OFFSET = np.array([0.2, 0.15, -0.1, 0.2, 0.3, 0.4, 0.5])
THICK_LINKS = ("base", "link1", "link2", "link3", "link4", "link5")


def random_gaussians(points: np.ndarray, rng: np.random.Generator, sigma=(0.002, 0.008)):
    """Gaussians at points (meters) with random sizes, orientations, colours (SH degree 1)."""
    n = len(points)
    q = rng.normal(size=(n, 4))
    return GaussianSet(
        means=torch.as_tensor(points, dtype=torch.float32),
        log_scales=torch.as_tensor(np.log(rng.uniform(*sigma, size=(n, 3))), dtype=torch.float32),
        rotations=torch.as_tensor(q / np.linalg.norm(q, axis=1, keepdims=True)).float(),
        opacity_logits=torch.as_tensor(rng.normal(1.0, 0.5, n), dtype=torch.float32),
        sh=torch.as_tensor(rng.normal(0, 0.3, (n, 4, 3)), dtype=torch.float32),
    )


def winding_numbers(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Generalised winding number of a closed mesh at points (N,): ~1 inside, ~0 outside
    (van Oosterom-Strackee solid angles), an inside test independent of ray casting."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    out = np.zeros(len(points))
    for lo in range(0, len(points), 32):
        d = tri[None] - points[lo : lo + 32, None, None]  # (P, F, 3 corners, 3)
        a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        dot = lambda u, v: np.einsum("pfi,pfi->pf", u, v)  # noqa: E731
        div = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        out[lo : lo + 32] = 2 * np.arctan2(det, div).sum(axis=1) / (4 * np.pi)
    return out


def inside_any(points: np.ndarray, meshes) -> np.ndarray:
    """(N,) bool: inside one of the closed meshes (by winding number)."""
    inside = np.zeros(len(points), dtype=bool)
    for _, mesh in meshes:
        if not mesh.is_watertight:
            continue
        lo, hi = mesh.bounds
        cand = np.flatnonzero(((points >= lo) & (points <= hi)).all(axis=1) & ~inside)
        if len(cand):
            inside[cand] = winding_numbers(points[cand], mesh) > 0.5
    return inside


def posed_robot_meshes(robot, link_poses) -> list[tuple[str, trimesh.Trimesh]]:
    out = []
    for part in robot_link_meshes(robot):
        mesh = trimesh.load(part.path, force="mesh")
        mesh.apply_scale(part.scale)
        mesh.apply_transform(link_poses[part.link] @ part.link_T_visual)
        out.append((part.link, mesh))
    return out


@cache
def synthetic():
    """(scene, robot, composer, parts, (tree, meshes)): parts maps a component name to its
    Gaussians in the robot base frame (concatenated in this order); tree holds dense samples
    of the meshes, the robot's visual meshes posed at the capture joints."""
    manifest = parse_manifest((EXAMPLE / "manifest.json").read_text())
    scene = compose_scene(manifest)
    robot = get_robot("xarm7")
    fallback = robot_rig_from_meshes(robot)
    composer = FrameComposer(SceneSplats(support_gaussians(scene), fallback, {}), robot,
                             manifest.cameras)  # fmt: skip
    capture = composer.link_poses(scene.robot.capture_joint_positions, 1.0)
    rng = np.random.default_rng(7)
    # The "trained" robot: sampled more coarsely and with another seed than the fallback.
    observed = robot_rig_from_meshes(robot, spacing_m=0.005, hand_spacing_m=0.0025, seed=11)
    robot_parts = dict(observed.links)

    meshes = posed_robot_meshes(robot, capture)
    dense = np.concatenate([trimesh.sample.sample_surface(m, 40000, seed=1)[0] for _, m in meshes])
    tree = cKDTree(dense)
    # Gaussians 1.5 cm deep inside the thick links (a trained splat puts some there too).
    interior = []
    for link, mesh in meshes:
        if link in THICK_LINKS:
            p, face = trimesh.sample.sample_surface(mesh, 200, seed=2)
            p = p - 0.015 * mesh.face_normals[face]
            interior.append(p[winding_numbers(p, mesh) > 0.5])
    interior = np.concatenate(interior)
    interior = interior[tree.query(interior)[0] > 0.012]
    # Background right next to the arm: a shell 7-9.5 mm off its surface (beyond the link
    # capture band, inside the removal band: must go, to no link) and a halo 3-4 cm off it
    # (must stay).
    surface, face_normals = [], []
    for _, mesh in meshes:
        p, face = trimesh.sample.sample_surface(mesh, 150, seed=4)
        surface.append(p)
        face_normals.append(mesh.face_normals[face])
    surface, face_normals = np.concatenate(surface), np.concatenate(face_normals)
    shell = surface + rng.uniform(0.007, 0.0095, (len(surface), 1)) * face_normals
    # Offsets along face normals can land inside concave or thin parts: keep the ones that
    # really are 7.8-9.5 mm off (dense samples overestimate a distance by about a millimetre).
    shell_d = tree.query(shell)[0]
    shell = shell[(shell_d > 0.0078) & (shell_d < 0.0095) & ~inside_any(shell, meshes)]
    halo = surface + rng.uniform(0.03, 0.04, (len(surface), 1)) * face_normals
    halo = halo[(tree.query(halo)[0] > 0.025) & ~inside_any(halo, meshes)]

    lo, hi = np.array([0.1, -0.45, 0.005]), np.array([0.9, 0.45, 0.5])
    block = scene.object("blue_block")
    in_block = np.asarray(block.initial_pose.position) + rng.uniform(-0.015, 0.015, (80, 3))
    far = rng.normal(size=(60, 3))
    far = far / np.linalg.norm(far, axis=1, keepdims=True) * rng.uniform(4, 20, (60, 1))
    parts = {
        **{f"robot:{name}": g for name, g in robot_parts.items()},
        "interior": random_gaussians(interior, rng, sigma=(0.002, 0.004)),
        "shell": random_gaussians(shell, rng, sigma=(0.0002, 0.0005)),
        "halo": random_gaussians(halo, rng, sigma=(0.001, 0.002)),
        "slab": support_gaussians(scene, spacing_m=0.008, seed=3),
        "clutter": random_gaussians(rng.uniform(lo, hi, (4000, 3)), rng),
        "in_block": random_gaussians(in_block, rng, sigma=(0.002, 0.004)),
        "far": random_gaussians(far, rng),
    }
    posed = {}
    for name, g in parts.items():
        if name.startswith("robot:"):
            g = transform_gaussians(g, capture[name.removeprefix("robot:")])
        posed[name] = g
    return scene, robot, composer, posed, (tree, meshes)


def component_slices(parts) -> dict[str, slice]:
    out, start = {}, 0
    for name, g in parts.items():
        out[name] = slice(start, start + len(g))
        start += len(g)
    return out


@cache
def decomposed():
    scene, robot, _, parts, _ = synthetic()
    g_base = concat_gaussians(list(parts.values()))
    g_sfm = bake_alignment(g_base, SFM_FROM_BASE)
    g_back = bake_alignment(g_sfm, SFM_FROM_BASE.inverse())
    result = decompose_scene(g_back, robot, scene.robot.capture_joint_positions, scene,
                             DecomposeParams())  # fmt: skip
    return g_base, g_sfm, g_back, result


def test_bake_alignment_recovers_base_frame_gaussians():
    g_base, g_sfm, g_back, _ = decomposed()
    # The fake SfM frame really is elsewhere, at another scale, where Sim3 itself puts it.
    assert (g_sfm.means - g_base.means).abs().max() > 1.0
    expected = SFM_FROM_BASE.apply(g_base.means.double().numpy())
    np.testing.assert_allclose(g_sfm.means.double().numpy(), expected, atol=3e-5, rtol=0)
    torch.testing.assert_close(g_sfm.log_scales, g_base.log_scales + math.log(2.7))
    torch.testing.assert_close(g_back.means, g_base.means, atol=1e-5, rtol=0)
    torch.testing.assert_close(g_back.log_scales, g_base.log_scales, atol=1e-5, rtol=0)
    torch.testing.assert_close(g_back.sh, g_base.sh, atol=1e-4, rtol=0)


def test_background_is_robot_free_and_keeps_the_scene():
    _, _, _, parts, (tree, meshes) = synthetic()
    g_base, _, _, result = decomposed()
    labels, stats, where = result.labels, result.stats, component_slices(parts)
    # Independent of the decomposer's open3d queries: dense samples of the posed meshes.
    bg = result.background.means.double().numpy()
    near = (tree.query(bg)[0] < 0.01) | inside_any(bg, meshes)
    assert near.mean() < 0.01, f"{near.mean():.4f} of the background within 1 cm of the robot"
    assert stats.background_near_robot_fraction < 0.01
    scene_kept = np.concatenate([labels[where["slab"]], labels[where["clutter"]]])
    assert (scene_kept == LABEL_BACKGROUND).mean() > 0.95
    robot_labels = np.concatenate([labels[s] for n, s in where.items() if n.startswith("robot")])
    assert (robot_labels >= 0).mean() > 0.99  # captured by some link
    assert (labels[where["interior"]] != LABEL_BACKGROUND).all()
    assert (labels[where["shell"]] != LABEL_BACKGROUND).all()
    assert (labels[where["shell"]] == LABEL_NEAR_ROBOT).mean() > 0.95  # dropped, not captured
    assert (labels[where["halo"]] == LABEL_BACKGROUND).mean() > 0.99
    assert (labels[where["far"]] == LABEL_OUTLIER).all()
    assert (labels[where["in_block"]] == LABEL_IN_OBJECT).all()
    # Each robot Gaussian went to the link it was sampled from.
    for name, s in where.items():
        if name.startswith("robot:"):
            own = result.rig_links.index(name.removeprefix("robot:"))
            assert (labels[s] == own).mean() > 0.9, name
    assert stats.total == len(g_base) == (
        stats.background + stats.removed_outliers + stats.removed_near_robot
        + stats.removed_in_objects
    )  # fmt: skip
    assert stats.background == len(result.background)
    assert stats.captured_by_links == sum(stats.per_link.values())


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_link_splats_follow_fk_at_a_new_configuration():
    scene, _, composer, _, _ = synthetic()
    _, _, _, result = decomposed()
    assert set(result.link_sources.values()) == {"reconstruction"}
    q = np.asarray(scene.robot.capture_joint_positions) + NEW_Q_OFFSET
    poses = composer.link_poses(q, 1.0)
    fallback = composer.splats.rig
    # The manifest's fixed camera sees the base and the hand; a second one sees the whole arm.
    cameras = {
        "fixed": composer.front.scaled(320, 240),
        "side": Camera.look_at((1.3, 1.0, 0.9), (0.2, 0.0, 0.3), width=320, height=240, fx=260),
    }
    ious: dict[str, dict[str, float]] = {}
    for view, camera in cameras.items():

        def silhouette(links, camera=camera):
            g = RobotRig(links).posed(poses)
            return composer.render_view(g, camera).alpha.numpy() > 0.5

        ious[view] = {"arm": iou(silhouette(result.rig.links), silhouette(fallback.links))}
        for name in result.rig_links:
            mesh = silhouette({name: fallback.links[name]})
            if mesh.sum() >= 150:  # fewer pixels give no stable ratio at this size
                ours = silhouette({name: result.rig.links[name]})
                ious[view][name] = iou(ours, mesh)
    assert set(ious["side"]) >= {"arm", *result.rig_links[:8]}, ious
    assert min(min(v.values()) for v in ious.values()) >= 0.85, ious


def test_save_and_load_round_trip(tmp_path):
    _, _, _, result = decomposed()
    path = save_decomposition(result, tmp_path / "assets")
    loaded = load_decomposition(tmp_path / "assets")

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.tensors(), b.tensors(), strict=True))

    assert same(loaded.background, result.background)
    assert list(loaded.rig.links) == list(result.rig.links)
    assert all(same(loaded.rig.links[n], g) for n, g in result.rig.links.items())
    assert list(loaded.objects) == ["blue_block", "red_bowl"]
    assert all(same(loaded.objects[n], g) for n, g in result.objects.items())
    doc = json.loads(path.read_text())
    assert doc["units"] == "meters" and doc["stats"]["total"] == result.stats.total
    assert {e["source"] for e in doc["links"].values()} == {"reconstruction"}
    for name, entry in doc["objects"].items():
        pieces = [trimesh.load(tmp_path / "assets" / p, force="mesh")
                  for p in entry["collision_meshes"]]  # fmt: skip
        extent = trimesh.util.concatenate(pieces).extents
        np.testing.assert_allclose(extent, result.object_collision[name].size_m, rtol=0.05)
    _assert_no_worker_paths(doc)


def _assert_no_worker_paths(doc) -> None:
    """decomposition.json is published as an artifact: every path in it is relative."""
    if isinstance(doc, dict):
        for value in doc.values():
            _assert_no_worker_paths(value)
    elif isinstance(doc, list):
        for value in doc:
            _assert_no_worker_paths(value)
    elif isinstance(doc, str):
        assert not doc.startswith(("/", "~", "\\")) and ":\\" not in doc and ".." not in doc, doc


def test_links_seen_too_little_come_from_the_mesh_fallback():
    scene, robot, _, parts, _ = synthetic()
    link3 = parts["robot:link3"]
    corner = link3.means[0]
    patch = torch.argsort((link3.means - corner).norm(dim=1))[:200]  # one small patch
    thinned = dict(parts)
    thinned["robot:link1"] = subset(parts["robot:link1"], torch.arange(10))
    thinned["robot:link3"] = subset(link3, patch)
    del thinned["robot:left_finger"]
    params = DecomposeParams(seed=5)
    result = decompose_scene(concat_gaussians(list(thinned.values())), robot,
                             scene.robot.capture_joint_positions, scene, params)  # fmt: skip
    from_mesh = {n for n, s in result.link_sources.items() if s == "mesh"}
    assert from_mesh == {"link1", "link3", "left_finger"}
    assert result.stats.link_coverage["link3"] < params.min_link_coverage
    assert result.stats.link_coverage["link2"] > 0.9
    mesh_rig = robot_rig_from_meshes(robot, seed=5)
    for name in from_mesh:
        assert torch.equal(result.rig.links[name].means, mesh_rig.links[name].means)


def test_params_refuse_a_capture_band_wider_than_the_removal_band():
    with pytest.raises(ValueError, match="link_capture_m"):
        DecomposeParams(robot_margin_m=0.01, link_capture_m=0.02)
    with pytest.raises(ValueError, match="inside_rays"):
        DecomposeParams(inside_rays=2)
