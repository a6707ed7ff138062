"""Unit tests of the particle optimiser (services/planner/tamp/particles.py) and its sphere
model on the shipped BlockIntoBowl scene (xArm7): satisfying particles reach their targets,
infeasibility is a result with counted violations, and unsolvable skeletons say why."""

from __future__ import annotations

from functools import cache
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from services.core.geometry import pose_matrix
from services.core.manifest import parse_manifest
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.domain import enumerate_skeletons
from services.planner.tamp.particles import (
    Manipulation,
    ParticleOptimiser,
    ParticleParams,
    combine_manipulations,
    diverse_first,
    footprint_corners,
    footprints_overlap,
    rest_heights,
    skeleton_manipulations,
)
from services.planner.tamp.spheres import Boxes, robot_link_spheres, sphere_box_penetration
from services.planner.taskspec import initial_state, object_types
from services.planner.taskspec.spec import build_task_spec
from services.robots import get_robot
from services.robots.kinematics import RobotKinematics
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES


@cache
def setup(example: str = "block_into_bowl"):
    manifest = parse_manifest((EXAMPLES / example / "manifest.json").read_text())
    scene = compose_scene(manifest)
    spec = build_task_spec(manifest.instruction, scene, translator="offline")
    types = object_types(scene)
    skeletons = enumerate_skeletons(initial_state(scene), spec.goals, types).skeletons
    with World(scene) as world:
        world.step(60)
        poses = {n: world.object_pose(n) for n in world.object_names}
        hand = world.hand_links
        with CollisionChecker(world) as checker:
            limits = checker.joint_limits
    robot = get_robot(scene.robot.name)
    kin = RobotKinematics(robot)
    return SimpleNamespace(
        scene=scene,
        spec=spec,
        types=types,
        skeletons=skeletons,
        poses=poses,
        kin=kin,
        limits=limits,
        hand=hand,
    )


def optimiser(**overrides) -> ParticleOptimiser:
    s = setup()
    params = ParticleParams(**({"particles": 300} | overrides))
    return ParticleOptimiser(
        s.kin, robot_link_spheres(s.kin.config), s.limits, params, hand_links=s.hand
    )


def test_satisfying_particles_reach_their_grasp_and_placement():
    s = setup()
    scene, types, skeletons, poses, kin, limits = (
        s.scene,
        s.types,
        s.skeletons,
        s.poses,
        s.kin,
        s.limits,
    )
    solution = optimiser().solve(skeletons[0], scene, poses, types, np.random.default_rng(0))
    assert solution.success, solution.reason
    assert solution.satisfied >= 1 and solution.candidates
    costs = [c.cost for c in solution.candidates]
    assert costs == sorted(costs)
    (m,) = solution.manipulations
    assert (m.obj, m.target, m.kind) == ("blue_block", "red_bowl", "in")
    for cand in solution.candidates:
        (choice,) = cand.choices
        q = torch.as_tensor(np.stack([choice.q_pick, choice.q_place]))
        tcp = kin.tcp_pose(q).numpy()
        want_pick = pose_matrix(*poses["blue_block"]) @ choice.obj_from_tcp
        want_place = pose_matrix(*choice.placement) @ choice.obj_from_tcp
        assert np.linalg.norm(tcp[0, :3, 3] - want_pick[:3, 3]) <= 0.002
        assert np.linalg.norm(tcp[1, :3, 3] - want_place[:3, 3]) <= 0.002
        assert np.all(q.numpy() >= limits[:, 0] - 1e-9) and np.all(q.numpy() <= limits[:, 1] + 1e-9)
        # The placement lies in the bowl's footprint, above its floor.
        bowl_pos = poses["red_bowl"][0]
        assert np.linalg.norm(choice.placement[0][:2] - bowl_pos[:2]) < 0.08 - 0.02
        assert choice.grasp_width_m <= 0.08


def test_same_seed_same_particles_other_seed_differs():
    s = setup()
    scene, types, skeletons, poses = s.scene, s.types, s.skeletons, s.poses
    a = optimiser().solve(skeletons[0], scene, poses, types, np.random.default_rng(3))
    b = optimiser().solve(skeletons[0], scene, poses, types, np.random.default_rng(3))
    c = optimiser().solve(skeletons[0], scene, poses, types, np.random.default_rng(4))
    qa = a.candidates[0].choices[0].q_pick
    np.testing.assert_array_equal(qa, b.candidates[0].choices[0].q_pick)
    assert not np.array_equal(qa, c.candidates[0].choices[0].q_pick)


def test_an_unreachable_object_is_a_result_with_counted_violations():
    s = setup()
    scene, types, skeletons, poses = s.scene, s.types, s.skeletons, s.poses
    far = dict(poses)
    far["blue_block"] = (np.array([1.6, 0.0, 0.02]), poses["blue_block"][1])
    solution = optimiser().solve(skeletons[0], scene, far, types, np.random.default_rng(0))
    assert not solution.success
    assert solution.candidates == ()
    assert solution.violations["reachability"] == 300
    assert "none of 300 particles satisfied" in solution.reason
    assert "reachability 300" in solution.reason


def test_a_push_skeleton_says_it_cannot_be_solved():
    s = setup()
    types, skeletons = s.types, s.skeletons
    push = next(s for s in skeletons if "Push" in s.operators)
    reason = skeleton_manipulations(push, types)
    assert isinstance(reason, str) and "push" in reason


def test_fruit_packing_places_both_fruit_apart_on_the_plate():
    s = setup("fruit_packing")
    scene = s.scene
    opt = ParticleOptimiser(
        s.kin,
        robot_link_spheres(s.kin.config),
        s.limits,
        ParticleParams(particles=400),
        hand_links=s.hand,
    )
    solution = opt.solve(s.skeletons[0], scene, s.poses, s.types, np.random.default_rng(1))
    assert solution.success, solution.reason
    assert [m.obj for m in solution.manipulations] == ["banana", "peach"]
    banana, peach = solution.candidates[0].choices
    corners = [
        footprint_corners(c.placement[0][None], c.placement[1][None], scene.object(n).size_m)
        for c, n in ((banana, "banana"), (peach, "peach"))
    ]
    assert not footprints_overlap(corners[0], corners[1])[0]


def _square(cx: float, cy: float, half: float = 0.02) -> np.ndarray:
    return np.array(
        [
            [cx - half, cy - half],
            [cx + half, cy - half],
            [cx + half, cy + half],
            [cx - half, cy + half],
        ]
    )


def test_combination_takes_each_manipulation_from_its_best_particle_without_overlap():
    on_plate = [Manipulation("a", "plate", "on", 1, 3), Manipulation("b", "plate", "on", 5, 7)]
    # Particle 0 satisfies only manipulation a, particle 1 only b (no single particle does
    # both); particle 2 satisfies b but puts it where particle 0 put a.
    ok = [[0], [1, 2]]
    costs = [[1.0, 9.0, 9.0], [9.0, 3.0, 2.0]]
    corners = [
        np.stack([_square(0.0, 0.0), _square(0.5, 0.5), _square(0.9, 0.9)]),
        np.stack([_square(0.5, 0.5), _square(0.2, 0.0), _square(0.0, 0.0)]),
    ]
    combos = combine_manipulations(on_plate, ok, costs, corners, beam=8)
    assert combos == [((0, 1), 4.0)]  # (0, 2) is cheaper but overlaps
    elsewhere = [on_plate[0], Manipulation("b", "bowl", "in", 5, 7)]
    combos = combine_manipulations(elsewhere, ok, costs, corners, beam=8)
    assert [ks for ks, _ in combos] == [(0, 2), (0, 1)]  # other targets never clash
    assert combine_manipulations(on_plate, [[0], []], costs, corners, beam=8) == []


def test_candidates_differ_in_their_grasps_first():
    ranked = [5, 6, 7, 8]
    keys = [(0, 1), (0, 1), (2, 1), (0, 1)]
    assert diverse_first(ranked, keys, 3) == [5, 7, 6]
    assert diverse_first(ranked, keys, 10) == [5, 7, 6, 8]


def test_spheres_cover_the_links_and_box_penetration_is_signed_distance():
    spheres = robot_link_spheres(get_robot("xarm7"))
    assert len(spheres) > 20 and np.all(spheres.radii > 0)
    boxes = Boxes(("b",), np.eye(4)[None], np.array([[0.1, 0.1, 0.1]]))
    centres = torch.tensor([[[0.0, 0.0, 0.15], [0.0, 0.0, 0.3], [0.0, 0.0, 0.0]]])
    depth = sphere_box_penetration(centres, torch.tensor([0.06, 0.06, 0.01]), boxes)
    np.testing.assert_allclose(depth[0, :, 0].numpy(), [0.01, 0.0, 0.11], atol=1e-6)


def test_rest_heights_follow_the_bowl_floor():
    s = setup()
    scene, poses = s.scene, s.poses
    bowl = scene.object("red_bowl")
    pos = poses["red_bowl"][0]
    centre = rest_heights(
        bowl, poses["red_bowl"], pos[None], np.array([[1.0, 0, 0, 0]]), (0.04,) * 3
    )
    rim = rest_heights(
        bowl,
        poses["red_bowl"],
        (pos + np.array([0.06, 0, 0]))[None],
        np.array([[1.0, 0, 0, 0]]),
        (0.04,) * 3,
    )
    bottom = pos[2] - bowl.size_m[2] / 2
    assert bottom < centre[0] < rim[0] <= pos[2] + bowl.size_m[2] / 2 + 1e-6


@pytest.mark.parametrize("bad", [{"particles": 0}, {"home_fraction": 2.0}, {"position_tol_m": 0}])
def test_params_validate(bad):
    with pytest.raises(ValueError):
        ParticleParams(**bad)
