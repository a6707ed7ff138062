"""Unit tests of augmentation (services/planner/augment): subtasks from the plan's
annotations, rigid segment transfer into the new object frame, collision-free bridges, each
plausibility check on hand-made trajectories, and byte-identical accepted trials whatever the
sharding."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.core.geometry import pose_matrix
from services.core.manifest import parse_manifest
from services.planner.augment.generate import (
    Augmenter,
    AugmentParams,
    AugmentReport,
    symmetric_frame,
)
from services.planner.augment.plausibility import (
    PlausibilityParams,
    bumped_before_grasp,
    check_plausibility,
    dragged_along_support,
    joint_overspeed,
    static_objects_disturbed,
)
from services.planner.augment.shards import run_augment_shard
from services.planner.augment.subtasks import segment_subtasks, skeleton_steps
from services.planner.tamp.demos import TampParams, generate_source_demos
from services.planner.tamp.motion import densify
from services.planner.tamp.particles import ParticleParams
from services.planner.taskspec.recording import SimFrame
from services.planner.taskspec.spec import build_task_spec
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES

P = PlausibilityParams()


@cache
def block_into_bowl():
    manifest = parse_manifest((EXAMPLES / "block_into_bowl" / "manifest.json").read_text())
    scene = compose_scene(manifest)
    spec = build_task_spec(manifest.instruction, scene, translator="offline")
    params = TampParams(particles=ParticleParams(particles=300))
    demos, _ = generate_source_demos(scene, spec, demos=3, seed=21, params=params)
    assert len(demos) == 3
    return scene, spec, demos


def test_subtasks_come_from_the_annotations():
    _, _, demos = block_into_bowl()
    demo = demos[0]
    grasp, place = segment_subtasks(demo)
    assert (grasp.kind, grasp.obj, grasp.ref, grasp.step) == (
        "grasp",
        "blue_block",
        "blue_block",
        1,
    )
    assert (place.kind, place.obj, place.ref, place.step) == ("place", "blue_block", "red_bowl", 3)
    assert 0 < grasp.start < grasp.stop <= place.start < place.stop < len(demo)
    # The grasp subtask runs past the post-grasp lift: the block is up when it ends.
    lifted = demo.object_poses[grasp.stop - 1, 0, 2] - demo.object_poses[0, 0, 2]
    assert lifted > 0.05
    # Homing after the last Place is not part of any subtask.
    assert np.all(demo.step[place.stop :] != 3)
    assert skeleton_steps(demo.skeleton)[3] == (
        "Place",
        ("blue_block", "?g2", "?p4", "red_bowl", "?q3"),
    )


def test_a_demo_without_pick_place_pairs_is_refused():
    _, _, demos = block_into_bowl()
    broken = replace(demos[0], step=np.zeros_like(demos[0].step))
    with pytest.raises(ValueError, match="pick/place pairs"):
        segment_subtasks(broken)


@pytest.mark.parametrize("symmetry", [math.pi / 2, math.pi, None])
def test_a_carried_segment_keeps_its_pose_relative_to_the_object(symmetry):
    rng = np.random.default_rng(0)
    src = (np.array([0.4, 0.1, 0.02]), _yaw_quat(0.3))
    new = (np.array([0.5, -0.2, 0.02]), _yaw_quat(2.0))
    source_frame = pose_matrix(*src)
    frame = symmetric_frame(src, new, symmetry)
    np.testing.assert_allclose(frame[:3, 3], new[0], atol=1e-12)
    if symmetry is not None:  # the frame is the new pose turned by a multiple of the symmetry
        turn = np.linalg.inv(pose_matrix(*new)) @ frame
        angle = math.atan2(turn[1, 0], turn[0, 0])
        assert abs(angle / symmetry - round(angle / symmetry)) < 1e-9
    carry = frame @ np.linalg.inv(source_frame)
    for _ in range(5):
        ee = pose_matrix(rng.normal(size=3) * 0.1, _yaw_quat(rng.uniform(-3, 3)))
        moved = carry @ ee
        np.testing.assert_allclose(
            np.linalg.inv(frame) @ moved, np.linalg.inv(source_frame) @ ee, atol=1e-12
        )


def test_a_place_prefers_the_source_that_held_the_object_the_same_way():
    scene, spec, demos = block_into_bowl()
    # Only the bowl's distance counts without the in-hand term; with it, holding the block
    # as source k did makes source k the first choice for the place, wherever the bowl is.
    with Augmenter(scene, spec, demos, params=AugmentParams(in_hand_weight=0.0)) as aug:
        names = aug.world.object_names
        place = next(s for s, sub in enumerate(aug.template) if sub.kind != "grasp")
        start = demos[0].initial_poses
        poses = {n: (start[i, :3], start[i, 3:]) for i, n in enumerate(names)}
        plain = aug.sources_by_distance(place, poses)
    with Augmenter(scene, spec, demos, params=AugmentParams(in_hand_weight=100.0)) as aug:
        for k, demo in enumerate(demos):
            sub = aug.subtasks[k][place]
            i_obj = names.index(sub.obj)
            obj, ee = demo.object_poses[sub.start, i_obj], demo.ee_pose[sub.start]
            held = np.linalg.inv(pose_matrix(ee[:3], ee[3:])) @ pose_matrix(obj[:3], obj[3:])
            assert aug.sources_by_distance(place, poses, held)[0] == k
        assert aug.sources_by_distance(place, poses) == plain


def _yaw_quat(yaw: float) -> np.ndarray:
    x, y, z, w = Rotation.from_euler("z", yaw).as_quat()
    return np.array([w, x, y, z])


def test_a_bridge_through_an_obstacle_is_replanned_collision_free():
    scene, spec, demos = block_into_bowl()
    with Augmenter(scene, spec, demos) as aug:
        home = np.asarray(aug.world.robot.home)
        checker = aug.checker
        a = home.copy()
        b = home.copy()
        a[0], b[0] = -0.9, 0.9  # sweep across the table
        # A wall straight across the sweep, higher than the arm's reach at the base.
        tcp = checker.tcp_pose(home)[:3, 3]
        checker.add_box("wall", [0.02, 0.02, 0.35], [tcp[0], 0.0, 0.35])
        line = densify(np.stack([a, b]), 0.02)
        assert any(not checker.is_valid(q) for q in line)
        path = aug._bridge(a, b, None, seed=0)
        assert not isinstance(path, str), path
        np.testing.assert_allclose(path[0], a, atol=1e-6)
        np.testing.assert_allclose(path[-1], b, atol=1e-6)
        assert all(checker.is_valid(q) for q in densify(path, 0.005))


# --- plausibility, on hand-made frames ---------------------------------------------------------


def frames(block_xyz, bowl_xyz, *, pinched=None, arm=None, dt=0.05) -> list[SimFrame]:
    out = []
    for i, (bp, wp) in enumerate(zip(block_xyz, bowl_xyz, strict=True)):
        held = frozenset({"blue_block"}) if pinched is not None and pinched[i] else frozenset()
        out.append(
            SimFrame(
                t=i * dt,
                objects={
                    "blue_block": (tuple(bp), (1.0, 0.0, 0.0, 0.0)),
                    "red_bowl": (tuple(wp), (1.0, 0.0, 0.0, 0.0)),
                },
                tcp=((bp[0], bp[1], bp[2] + 0.02), (0.0, 1.0, 0.0, 0.0)),
                gripper_opening=0.0 if held else 1.0,
                finger_contacts=held,
                joint_positions=(),
                joint_velocities=(),
                contacts=frozenset(),
                arm_positions=tuple(arm[i]) if arm is not None else (0.0,) * 7,
            )
        )
    return out


N = 20
STILL_BOWL = [(0.5, -0.15, 0.03)] * N
LIFT = [(0.4, 0.1, 0.02 + max(0, i - 5) * 0.01) for i in range(N)]
PINCHED = [i >= 5 for i in range(N)]
MOVED = frozenset({"blue_block"})


def test_a_clean_trajectory_passes_every_check():
    scene, _, _ = block_into_bowl()
    clean = frames(LIFT, STILL_BOWL, pinched=PINCHED)
    assert check_plausibility(clean, scene, MOVED, [3.0] * 7, P) is None


def test_static_disturbance_is_rejected():
    shoved = [(0.5 + 0.002 * i, -0.15, 0.03) for i in range(N)]
    why = static_objects_disturbed(frames(LIFT, shoved, pinched=PINCHED), MOVED, P)
    assert why is not None and why.startswith("static_disturbed: red_bowl")


def test_bumping_the_object_before_its_grasp_is_rejected():
    bumped = [(0.4 + (0.01 if i >= 2 else 0.0), 0.1, 0.02) for i in range(5)] + LIFT[5:]
    why = bumped_before_grasp(frames(bumped, STILL_BOWL, pinched=PINCHED), MOVED, P)
    assert why is not None and why.startswith("pre_grasp_bump: blue_block")
    assert bumped_before_grasp(frames(LIFT, STILL_BOWL, pinched=PINCHED), MOVED, P) is None


def test_dragging_along_the_support_is_rejected():
    scene, _, _ = block_into_bowl()
    dragged = [(0.4 + 0.01 * i, 0.1, 0.02) for i in range(N)]
    why = dragged_along_support(frames(dragged, STILL_BOWL, pinched=[True] * N), scene, P)
    assert why is not None and why.startswith("drag: blue_block")
    assert dragged_along_support(frames(LIFT, STILL_BOWL, pinched=PINCHED), scene, P) is None
    # Rolling a little under a still hand while the fingers close is not dragging.
    rolled = frames(dragged, STILL_BOWL, pinched=[True] * N)
    still = [f.__class__(**{**f.__dict__, "tcp": rolled[0].tcp}) for f in rolled]
    assert dragged_along_support(still, scene, P) is None


def test_joint_overspeed_is_rejected():
    fast = [[0.2 * i] + [0.0] * 6 for i in range(N)]  # 4 rad/s at 20 frames/s
    why = joint_overspeed(frames(LIFT, STILL_BOWL, arm=fast), [3.0] * 7, P)
    assert why is not None and why.startswith("overspeed: joint 0")
    assert joint_overspeed(frames(LIFT, STILL_BOWL, arm=fast), [5.0] * 7, P) is None


# --- determinism -----------------------------------------------------------------------------


def test_accepted_trials_are_byte_identical_with_one_or_four_shards(tmp_path):
    scene, spec, demos = block_into_bowl()
    one = run_augment_shard(scene, spec, demos, tmp_path / "one", seed=9, first_trial=0, trials=8)
    for shard in range(4):
        run_augment_shard(
            scene,
            spec,
            demos,
            tmp_path / f"four{shard}",
            seed=9,
            first_trial=2 * shard,
            trials=2,
        )
    a = sorted((tmp_path / "one" / "trials").glob("*.npz"))
    b = sorted(p for s in range(4) for p in (tmp_path / f"four{s}" / "trials").glob("*.npz"))
    assert one["accepted"] == len(a) >= 4
    assert [p.name for p in a] == [p.name for p in b]
    for x, y in zip(a, b, strict=True):
        assert x.read_bytes() == y.read_bytes(), x.name


def test_every_rejection_is_counted_with_a_reason():
    scene, spec, demos = block_into_bowl()
    report = AugmentReport()
    with Augmenter(scene, spec, demos, params=_strict()) as aug:
        for i in range(3):
            aug.trial(i, 0, report)
    assert report.trials == 3
    assert report.accepted + sum(report.rejections.values()) == 3
    assert report.rejections["plausibility:static_disturbed"] >= 1
    body = report.to_json()
    assert body["acceptance_rate"] == report.accepted / 3
    for reason in report.rejections:
        assert report.rejection_examples[reason]


def _strict():
    from services.planner.augment.generate import AugmentParams

    # A static object may not move at all: every trial that nudges the bowl is rejected.
    return AugmentParams(plausibility=PlausibilityParams(static_m=1e-6))
