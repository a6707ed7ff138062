"""Per-frame composition (services/renderer/compose.py): the robot rig posed by FK renders
the robot where pybullet draws it (silhouette IoU >= 0.9 against pybullet's segmentation
mask, fixed and wrist cameras), objects land at their recorded poses, and the front/wrist
images come out at the requested size."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from services.core.manifest import Intrinsics, Pose, parse_manifest
from services.planner.sim.world import World
from services.renderer.compose import (
    FrameComposer,
    _to_uint8,
    fallback_scene_splats,
)
from services.robots import get_robot
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES

EXAMPLE = EXAMPLES / "block_into_bowl"
SIZE = (640, 480)


@cache
def setup():
    manifest = parse_manifest((EXAMPLE / "manifest.json").read_text())
    scene = compose_scene(manifest)
    robot = get_robot("xarm7")
    splats = fallback_scene_splats(scene, robot)
    return manifest, scene, robot, FrameComposer(splats, robot, manifest.cameras, size=SIZE)


def pybullet_robot_mask(world: World, cam) -> np.ndarray:
    intr = Intrinsics(
        width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy
    )
    T = cam.world_from_camera
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    image = world.render_camera(intr, Pose(position=tuple(T[:3, 3]), orientation_wxyz=(w, x, y, z)))
    return (image.segmentation & ((1 << 24) - 1)) == world.bodies["robot"]


@pytest.mark.parametrize("offset", [0.2, -0.15])
def test_robot_silhouette_matches_pybullet(offset):
    _, scene, robot, comp = setup()
    q = np.asarray(robot.home) + offset
    with World(scene, visuals=True) as world:
        world.set_arm(q)
        world.step(1)
        g, links = comp.compose(q, 1.0, {}, background=False)
        for name, cam in (("front", comp.front), ("wrist", comp.wrist_camera(links))):
            alpha = comp.render_view(g, cam).alpha.numpy() > 0.5
            mask = pybullet_robot_mask(world, cam)
            assert mask.sum() > 2000, f"{name}: the robot is barely in view"
            iou = (alpha & mask).sum() / (alpha | mask).sum()
            assert iou >= 0.9, f"{name} camera: IoU {iou:.3f}"


def test_frames_render_both_cameras_with_objects_at_their_poses():
    _, scene, robot, comp = setup()
    block = scene.object("blue_block")
    moved = (np.array([0.45, 0.05, block.size_m[2] / 2]), np.array([1.0, 0, 0, 0]))
    front, wrist = comp.render_frame(robot.home, 1.0, {"blue_block": moved})
    assert front.shape == (SIZE[1], SIZE[0], 3) and front.dtype == np.uint8
    assert wrist.shape == front.shape and wrist.any()
    uv, depth = comp.front.project(moved[0][None])
    u, v = np.rint(uv[0]).astype(int)
    assert depth[0] > 0 and 0 <= u < SIZE[0] and 0 <= v < SIZE[1]
    pixel = front[v, u].astype(int)
    assert pixel[2] > pixel[0] + 60  # the blue block is drawn where it was put


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean()) / 255.0**2
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def test_static_background_compositing_matches_the_full_render():
    """The fixed camera's background rendered once with the robot and objects composited
    over it per frame stays within 40 dB PSNR of rendering everything per frame, on frames
    where the block rests on the support (the two layers interleave there) or is carried;
    the wrist camera, always rendered in full, is the same image bit for bit, and without
    static_background the front image is the plain render of the composed set."""
    _, scene, robot, comp = setup()
    size = (320, 240)
    full = FrameComposer(
        comp.splats, robot, _manifest().cameras, size=size, background_rgb=(0.6,) * 3
    )
    fast = FrameComposer(
        comp.splats, robot, _manifest().cameras, size=size, background_rgb=(0.6,) * 3,
        static_background=True,
    )  # fmt: skip
    block = scene.object("blue_block")
    rest = np.array([0.45, 0.05, block.size_m[2] / 2])
    frames = [
        (np.asarray(robot.home), 1.0, rest),
        (np.asarray(robot.home) + 0.2, 0.5, rest + np.array([0.05, -0.1, 0.0])),
        (np.asarray(robot.home) - 0.15, 0.0, rest + np.array([0.0, 0.0, 0.12])),
    ]
    for q, opening, position in frames:
        poses = {"blue_block": (position, np.array([1.0, 0.0, 0.0, 0.0]))}
        ref_front, ref_wrist = full.render_frame(q, opening, poses)
        front, wrist = fast.render_frame(q, opening, poses)
        assert _psnr(front, ref_front) >= 40.0
        np.testing.assert_array_equal(wrist, ref_wrist)
        g, _ = full.compose(q, opening, poses)
        np.testing.assert_array_equal(ref_front, full._image(g, full.front))
        background_only = (fast._front_layer[0].clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        assert (np.abs(front.astype(int) - background_only).max(-1) > 50).sum() > 500


@cache
def _manifest():
    return parse_manifest((EXAMPLE / "manifest.json").read_text())


def _frames(robot, scene):
    block = scene.object("blue_block")
    rest = np.array([0.45, 0.05, block.size_m[2] / 2])
    return [
        (np.asarray(robot.home), 1.0, rest),
        (np.asarray(robot.home) + 0.2, 0.5, rest + np.array([0.05, -0.1, 0.0])),
        (np.asarray(robot.home) - 0.15, 0.0, rest + np.array([0.0, 0.0, 0.12])),
    ]


def _torch_front_over_background(comp: FrameComposer, fg) -> torch.Tensor:
    """The torch expression the compiled front blend replaced, as a float64 (H, W, 3) rgb."""
    bg_rgb, bg_trans, bg_depth_cut, bg_own, colour = comp._background_layer()
    out = comp.render_view(fg, comp.front, background=(0.0, 0.0, 0.0))
    fg_rgb, fg_trans = out.rgb.double(), 1.0 - out.alpha.double()
    fg_first = fg_rgb + fg_trans[..., None] * bg_rgb
    bg_first = bg_own + bg_trans[..., None] * (fg_rgb + fg_trans[..., None] * colour)
    in_front = (out.depth <= bg_depth_cut) | (bg_trans >= 1.0)
    return torch.where(in_front[..., None], fg_first, bg_first)


def test_front_composite_kernel_is_the_torch_blend():
    """The compiled per-frame blend of the fixed camera gives the uint8 image of the torch
    expression it replaced (`_torch_front_over_background`, rounded by `_to_uint8`), exactly."""
    _, scene, robot, comp = setup()
    fast = FrameComposer(
        comp.splats, robot, _manifest().cameras, size=(320, 240), background_rgb=(0.6,) * 3,
        static_background=True,
    )  # fmt: skip
    for q, opening, position in _frames(robot, scene):
        poses = {"blue_block": (position, np.array([1.0, 0.0, 0.0, 0.0]))}
        fg, _ = fast.compose(q, opening, poses, background=False)
        np.testing.assert_array_equal(
            fast._front_over_background_uint8(fg), _to_uint8(_torch_front_over_background(fast, fg))
        )


def test_the_rig_posed_in_one_pass_is_each_link_transformed_and_concatenated():
    """RobotRig.posed (all links in one batched pass) gives what transform_gaussians per link
    and concat_gaussians give, SH bands included, to float32 rounding; a pose that is not a
    rigid transform is refused."""
    from services.renderer.compose import RobotRig
    from services.renderer.gaussians import concat_gaussians, transform_gaussians
    from services.renderer.random_scene import random_gaussians_in_view

    *_, comp = setup()
    rng = np.random.default_rng(7)
    links = {
        name: random_gaussians_in_view(comp.front, 40 + 9 * i, rng, sh_degree=3, sh_rest_std=0.3)
        for i, name in enumerate(("base", "upper", "hand"))
    }
    rig = RobotRig(links)
    for seed in range(3):
        r = Rotation.random(3, random_state=seed).as_matrix()
        poses = {}
        for k, name in enumerate(links):
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = r[k], rng.normal(size=3)
            poses[name] = m
        got = rig.posed(poses)
        want = concat_gaussians([transform_gaussians(g, poses[n]) for n, g in links.items()])
        for a, b in zip(got.tensors(), want.tensors(), strict=True):
            torch.testing.assert_close(a, b, atol=2e-6, rtol=1e-5)
    bad = dict(poses, hand=np.diag([1.0, 1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="rigid"):
        rig.posed(bad)


def test_the_compiled_uint8_conversion_rounds_as_the_numpy_expression():
    """compose._to_uint8's compiled pass (float32 frames) gives the numpy expression's bytes,
    edge values and out-of-range colours included."""
    rng = np.random.default_rng(3)
    rgb = rng.uniform(-0.2, 1.2, size=(48, 64, 3)).astype(np.float32)
    edges = np.array([0.0, 1.0, -0.0, 0.5 / 255, 1.5 / 255, 254.5 / 255, 1e-8, 0.99999994])
    rgb.reshape(-1)[: len(edges)] = edges.astype(np.float32)
    t = torch.from_numpy(rgb)
    want = (t.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(_to_uint8(t), want)
    d = t.double()  # other dtypes keep the numpy expression (in their own precision)
    want64 = (d.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(_to_uint8(d), want64)
