"""Synthetic captures: the rendered pixels follow the ground-truth intrinsics and poses, the
outputs are what a user uploads (valid manifest, H.264 video, stills), and a seed fixes
every byte."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tests.factories.paths import EXAMPLES

pytest.importorskip("pybullet")
av = pytest.importorskip("av")

from services.core.camera import (  # noqa: E402
    gl_projection,
    gl_view,
    look_at,
    project_points,
)
from services.core.errors import InvalidInput  # noqa: E402
from services.core.manifest import Intrinsics, parse_manifest  # noqa: E402
from services.core.scene import SceneDescription  # noqa: E402
from services.synthetic.capture import (  # noqa: E402
    load_capture_input,
    plan_capture,
    synthesize_capture,
)

BLOCK = EXAMPLES / "block_into_bowl"
FRUIT = EXAMPLES / "fruit_packing"
TINY = {"frames": 12, "size": (160, 120), "robot": "panda"}


def _marker_centroid(mask: np.ndarray, body: int) -> tuple[np.ndarray, int]:
    ys, xs = np.nonzero(mask == body)
    return np.array([xs.mean(), ys.mean()]) if len(xs) else np.full(2, np.nan), len(xs)


def test_projection_matrices_render_the_pinhole_model_to_a_fraction_of_a_pixel():
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        rng = np.random.default_rng(0)
        intr = Intrinsics(width=320, height=240, fx=301.7, fy=298.2, cx=171.3, cy=112.6)
        shape = p.createVisualShape(
            p.GEOM_SPHERE, radius=0.02, rgbaColor=[1, 0, 0, 1], physicsClientId=client
        )
        errors = []
        for _ in range(12):
            eye = rng.uniform([-1, -1, 0.3], [1, 1, 1.2])
            target = rng.uniform(-0.2, 0.2, 3)
            cam = look_at(eye, target, roll_rad=rng.uniform(-0.3, 0.3))
            point = target + rng.uniform(-0.15, 0.15, 3)
            body = p.createMultiBody(
                0, -1, shape, basePosition=point.tolist(), physicsClientId=client
            )
            *_, seg = p.getCameraImage(
                intr.width,
                intr.height,
                viewMatrix=gl_view(cam),
                projectionMatrix=gl_projection(intr),
                renderer=p.ER_TINY_RENDERER,
                physicsClientId=client,
            )
            mask = np.asarray(seg).reshape(intr.height, intr.width)
            centroid, count = _marker_centroid(mask, body)
            assert count > 20
            errors.append(np.linalg.norm(centroid - project_points(point, intr, cam)[0]))
            p.removeBody(body, physicsClientId=client)
        assert max(errors) < 0.5, errors
    finally:
        p.disconnect(client)


@pytest.fixture(scope="module")
def tiny_capture(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("capture")
    synthesize_capture(BLOCK / "manifest.json", out, seed=5, **TINY)
    return out


def test_capture_writes_the_upload_and_the_ground_truth(tiny_capture: Path):
    names = {"capture.mp4", "fixed_camera.png", "wrist_camera.png", "manifest.json"}
    assert names | {"ground_truth.json"} <= {p.name for p in tiny_capture.iterdir()}
    with av.open(str(tiny_capture / "capture.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        assert stream.codec_context.pix_fmt == "yuv420p"
        assert float(stream.average_rate) == 30
    assert len(frames) == 12 and frames[0].shape == (120, 160, 3)
    assert frames[0].std() > 20  # a textured scene, not a blank frame

    from PIL import Image

    manifest = parse_manifest((tiny_capture / "manifest.json").read_text())
    fixed = Image.open(tiny_capture / "fixed_camera.png")
    wrist = Image.open(tiny_capture / "wrist_camera.png")
    assert fixed.size == (
        manifest.cameras.fixed.intrinsics.width,
        manifest.cameras.fixed.intrinsics.height,
    )
    assert wrist.size == (
        manifest.cameras.wrist.intrinsics.width,
        manifest.cameras.wrist.intrinsics.height,
    )
    assert manifest.robot.name == "panda"
    assert {o.name for o in manifest.objects} == {"blue_block", "red_bowl"}

    truth = json.loads((tiny_capture / "ground_truth.json").read_text())
    assert len(truth["frames"]) == 12
    world_from_base = np.array(truth["world_from_robot_base"])
    assert np.linalg.norm(world_from_base[:2, 3]) > 1e-3 or abs(world_from_base[0, 1]) > 1e-3
    np.testing.assert_allclose(
        world_from_base @ np.array(truth["robot_base_from_world"]), np.eye(4), atol=1e-6
    )
    centre = np.array(truth["orbit"]["centre"])
    for frame in truth["frames"]:
        pose = np.array(frame["robot_base_from_camera"])
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
        assert 0.85 < np.linalg.norm(pose[:3, 3] - centre) < 1.45
        assert frame["intrinsics"]["width"] == 160
    assert all(not o["present_in_capture"] for o in truth["objects"])
    assert 240 <= truth["orbit"]["arc_deg"] <= 300


def test_ground_truth_projects_known_points_onto_the_rendered_pixels(tiny_capture: Path):
    """Markers at the (absent) objects' positions, rendered in the very world the capture
    filmed, land where the ground-truth intrinsics and poses project them."""
    import pybullet as p

    truth = json.loads((tiny_capture / "ground_truth.json").read_text())
    plan = plan_capture(BLOCK / "manifest.json", seed=5, **TINY)
    np.testing.assert_allclose(plan.world_from_base, truth["world_from_robot_base"], atol=1e-8)
    world = plan.build_world()
    try:
        shape = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, physicsClientId=world.client)
        points = [
            np.array(o["robot_base_from_object"])[:3, 3] + [0, 0, 0.06] for o in truth["objects"]
        ]
        markers = []
        for point in points:
            world_point = (plan.world_from_base @ np.append(point, 1.0))[:3]
            markers.append(
                p.createMultiBody(
                    0, -1, shape, basePosition=world_point.tolist(), physicsClientId=world.client
                )
            )
        checked = 0
        for frame in truth["frames"][::3]:
            k = frame["intrinsics"]
            intr = Intrinsics(**k)
            pose = np.array(frame["robot_base_from_camera"])
            _, mask = world.render(pose, intr, segmentation=True)
            for point, body in zip(points, markers, strict=True):
                expected = project_points(point, intr, pose)[0]
                centroid, count = _marker_centroid(mask, body)
                inside = 4 < expected[0] < k["width"] - 5 and 4 < expected[1] < k["height"] - 5
                if not inside or count < 6:
                    continue
                assert np.linalg.norm(centroid - expected) < 1.0, (
                    frame["index"],
                    centroid,
                    expected,
                )
                checked += 1
        assert checked >= 4
    finally:
        world.close()


def test_ground_truth_poses_are_the_poses_the_video_was_rendered_from(tiny_capture: Path):
    """Re-rendering the capture's world at frame 6's ground-truth pose reproduces the decoded
    frame up to compression; a pose 2 cm off does not."""
    truth = json.loads((tiny_capture / "ground_truth.json").read_text())
    with av.open(str(tiny_capture / "capture.mp4")) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)][6].astype(float)
    plan = plan_capture(BLOCK / "manifest.json", seed=5, **TINY)
    frame = truth["frames"][6]
    pose = np.array(frame["robot_base_from_camera"])
    shifted = pose.copy()
    shifted[:3, 3] += pose[:3, 0] * 0.02
    world = plan.build_world()
    try:
        intr = Intrinsics(**frame["intrinsics"])
        same = world.render(pose, intr)[0] * frame["exposure_gain"]
        off = world.render(shifted, intr)[0] * frame["exposure_gain"]
    finally:
        world.close()
    err_same = np.abs(np.clip(same, 0, 255) - decoded).mean()
    err_off = np.abs(np.clip(off, 0, 255) - decoded).mean()
    assert err_same < 6 and err_off > 2 * err_same, (err_same, err_off)


def test_a_seed_fixes_the_video_bytes_and_the_ground_truth(tiny_capture: Path, tmp_path: Path):
    synthesize_capture(BLOCK / "manifest.json", tmp_path / "again", seed=5, **TINY)
    for name in ("capture.mp4", "ground_truth.json", "manifest.json", "fixed_camera.png"):
        assert (tmp_path / "again" / name).read_bytes() == (tiny_capture / name).read_bytes(), name


def test_another_seed_films_another_session():
    a = plan_capture(BLOCK / "manifest.json", seed=5, **TINY)
    b = plan_capture(BLOCK / "manifest.json", seed=6, **TINY)
    assert not np.allclose(a.world_from_base, b.world_from_base)
    assert not np.allclose(a.camera_pose(0), b.camera_pose(0))


@pytest.mark.parametrize("example", [BLOCK, FRUIT])
def test_examples_validate_as_scene_and_manifest(example: Path):
    manifest = parse_manifest((example / "manifest.json").read_text())
    scene = SceneDescription.model_validate_json((example / "scene.json").read_text())
    assert manifest.instruction == scene.instruction
    assert {o.name for o in manifest.objects} == {o.name for o in scene.objects}
    assert {o.asset for o in scene.objects} <= {"block", "red_bowl", "plate", "banana", "peach"}
    for obj in scene.objects:
        x, y, z = obj.initial_pose.position
        assert 0.35 <= math.hypot(x, y) <= 0.65
        assert z == pytest.approx(obj.size_m[2] / 2)
    assert isinstance(load_capture_input(example / "scene.json"), SceneDescription)


def test_a_scene_becomes_an_upload_manifest_with_its_regions():
    plan = plan_capture(FRUIT / "scene.json", seed=1, **TINY)
    manifest = parse_manifest(plan.manifest.model_dump(mode="json"))
    assert manifest.robot.name == "panda"
    assert manifest.randomisation is not None
    assert "red_plate" in manifest.randomisation.per_object
    # A robot other than the one the input names is filmed at its own home joints.
    from services.robots import get_robot

    assert manifest.robot.capture_joint_positions == list(get_robot("panda").home)


def test_misuse_is_refused(tmp_path: Path):
    with pytest.raises(InvalidInput):
        plan_capture(BLOCK / "manifest.json", seed=0, frames=1)
    with pytest.raises(InvalidInput):
        plan_capture(BLOCK / "manifest.json", seed=0, size=(161, 120))
    with pytest.raises(InvalidInput):
        plan_capture(tmp_path / "missing.json", seed=0)
    (tmp_path / "bad.json").write_text('{"robot": {"name": "panda"}}')
    with pytest.raises(InvalidInput):
        plan_capture(tmp_path / "bad.json", seed=0)
