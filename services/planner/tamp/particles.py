"""The continuous layer of the planner (cuTAMP-style, on CPU with torch): a batch of
particles over a skeleton's free parameters -- per pick-and-place a grasp, a placement and
the Pick / Place configurations -- initialised from the grasp and placement samplers, then
descended on reachability (damped least squares on the TCP pose error through batched
FK), joint limits (projection) and collision (sphere-vs-box penetration, stepped in the
Jacobian's null space). Robot base frame, meters, radians, wxyz."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import torch
import trimesh
from scipy.spatial.transform import Rotation

from services.assets import get_asset
from services.core.geometry import pose_matrix, yaw_of
from services.core.scene import SceneDescription, SceneObject
from services.planner.tamp.domain import Skeleton
from services.planner.tamp.grasps import (
    GraspSet,
    cast_rays,
    sample_antipodal_grasps,
    top_down_grasps,
)
from services.planner.tamp.placements import sample_placements
from services.planner.tamp.spheres import Boxes, LinkSpheres, sphere_box_penetration
from services.planner.taskspec.vocabulary import BodyState, body, is_rounded
from services.robots.kinematics import RobotKinematics

Array = npt.NDArray[np.float64]
Pose = tuple[Array, Array]  # position (3,) m, orientation (4,) wxyz

# Container walls are modelled as five slabs this thick (meters) for the collision cost.
WALL_M = 0.008


@dataclass(frozen=True)
class ParticleParams:
    """How the particle optimiser searches. Tolerances decide when a particle satisfies
    the skeleton: TCP position / rotation error of every configuration and the deepest
    sphere penetration (the sphere model is conservative; an exact pybullet check follows)."""

    particles: int = 1000
    iterations: int = 20
    damping: float = 0.03
    step_limit_rad: float = 0.4
    collision_step: float = 2.0
    collision_every: int = 4
    position_tol_m: float = 0.002
    rotation_tol_rad: float = 0.03
    penetration_tol_m: float = 0.012
    max_grasp_width_m: float = 0.08
    antipodal_points: int = 300
    top_down_yaws: int = 6
    top_down_depth_fraction: float = 0.45
    min_grasp_depth_m: float = 0.012
    upright_tilt_deg: float = 8.0
    grasp_weight: float = 5.0
    release_clearance_m: float = 0.008
    placement_margin_m: float = 0.01
    rounded_margin_m: float = 0.02
    min_tcp_height_m: float = 0.012
    home_fraction: float = 0.5
    init_noise_rad: float = 0.35
    candidates: int = 12
    enough_satisfied: int = 64
    combination_beam: int = 48

    def __post_init__(self) -> None:
        if self.particles < 1 or self.iterations < 1 or self.candidates < 1:
            raise ValueError("particles, iterations and candidates must be >= 1")
        if not 0.0 <= self.home_fraction <= 1.0:
            raise ValueError("home_fraction is a fraction in [0, 1]")
        if min(self.position_tol_m, self.rotation_tol_rad, self.max_grasp_width_m) <= 0:
            raise ValueError("tolerances and max_grasp_width_m must be > 0")


@dataclass(frozen=True)
class Manipulation:
    """One pick-and-place of a skeleton: the object, where it goes ("on" a surface or
    "in" a container) and the indices of its Pick and Place steps."""

    obj: str
    target: str
    kind: str
    pick_step: int
    place_step: int


@dataclass(frozen=True)
class ManipulationChoice:
    """The continuous values one particle gives a Manipulation: the grasp (TCP in the
    object frame, 4x4, and jaw width m), the placement (object pose), and the Pick and
    Place arm configurations (radians)."""

    obj_from_tcp: Array
    grasp_width_m: float
    placement: Pose
    q_pick: Array
    q_place: Array


@dataclass(frozen=True)
class Candidate:
    """A satisfying particle: one choice per manipulation, and its cost (lower is better)."""

    choices: tuple[ManipulationChoice, ...]
    cost: float


@dataclass(frozen=True)
class SkeletonSolution:
    """solve_skeleton's outcome. success: some combination of particles satisfied every
    constraint (each manipulation's part from one particle, see combine_manipulations);
    satisfied: how many combinations (at most the beam); candidates best first.
    violations: how many particles failed each constraint (a particle can fail several).
    reason: why none satisfied (empty on success)."""

    success: bool
    manipulations: tuple[Manipulation, ...]
    candidates: tuple[Candidate, ...]
    satisfied: int
    particles: int
    iterations: int
    solve_s: float
    violations: Mapping[str, int] = field(default_factory=dict)
    reason: str = ""


def skeleton_manipulations(
    skeleton: Skeleton, types: Mapping[str, frozenset[str]]
) -> tuple[Manipulation, ...] | str:
    """The pick-and-place pairs of `skeleton` in order, or a reason string when the
    skeleton has a step the continuous layer cannot solve (Push) or an unpaired Pick."""
    out: list[Manipulation] = []
    open_pick: dict[str, int] = {}
    for i, step in enumerate(skeleton.steps):
        if step.operator == "Push":
            return f"step {i} {step}: the particle optimiser has no push parameterisation"
        if step.operator == "Pick":
            open_pick[step.arg("obj")] = i
        elif step.operator == "Place":
            obj, target = step.arg("obj"), step.arg("target")
            if obj not in open_pick:
                return f"step {i} {step}: Place without a Pick of {obj}"
            kind = "in" if "container" in types.get(target, ()) else "on"
            out.append(Manipulation(obj, target, kind, open_pick.pop(obj), i))
    if open_pick:
        return f"objects picked but never placed: {sorted(open_pick)}"
    return tuple(out)


def matrix_pose(matrix: Array) -> Pose:
    """(position (3,), wxyz (4,)) of a 4x4 matrix, w >= 0."""
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    q = np.array([w, x, y, z])
    return matrix[:3, 3].copy(), q if w >= 0 else -q


def grasp_matrices(grasps: GraspSet) -> Array:
    """(N, 4, 4) object-from-TCP matrices of a GraspSet."""
    out = np.tile(np.eye(4), (len(grasps), 1, 1))
    out[:, :3, :3] = grasps.rotation_matrices()
    out[:, :3, 3] = grasps.positions
    return out


def object_collision_mesh(obj: SceneObject) -> trimesh.Trimesh:
    """The object's collision mesh at its size (object frame, meters): the union of its
    asset's convex pieces, each re-hulled so faces point outwards."""
    asset = get_asset(obj.asset)
    scale = asset.scale_for(obj.size_m)
    hulls = [trimesh.convex.convex_hull(v * scale) for v in asset.collision_hulls]
    return trimesh.util.concatenate(hulls) if len(hulls) > 1 else hulls[0]


_SURFACE_CACHE: dict[tuple, tuple[Array, Array]] = {}
SURFACE_GRID = 32


def top_surface(obj: SceneObject) -> tuple[Array, Array]:
    """Height map of what an object dropped from above would land on: grid axis (G,) in
    the object frame (x and y both span the larger horizontal extent) and heights (G, G)
    of the first collision-mesh hit of a downward ray (object frame, meters; -size_z/2
    where a ray misses). Cached per asset and size."""
    key = (obj.asset, tuple(obj.size_m))
    if key not in _SURFACE_CACHE:
        mesh = object_collision_mesh(obj)
        half = np.asarray(obj.size_m, dtype=np.float64) / 2
        axis = np.linspace(-half[:2].max(), half[:2].max(), SURFACE_GRID)
        gx, gy = np.meshgrid(axis, axis, indexing="ij")
        top = half[2] + 0.01
        origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)])
        down = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
        dist, _ = cast_rays(origins, down, mesh.triangles, 0.0)
        heights = np.where(np.isfinite(dist), top - dist, -half[2]).reshape(gx.shape)
        _SURFACE_CACHE[key] = (axis, heights)
    return _SURFACE_CACHE[key]


def rest_heights(
    target: SceneObject, target_pose: Pose, positions: Array, wxyz: Array, size_m
) -> Array:
    """(N,) z (robot base frame) of the bottom of an object of extents size_m resting on
    `target`'s top surface at each (position, wxyz): the highest surface point under its
    footprint's corners, edge midpoints and centre."""
    axis, heights = top_surface(target)
    pts = footprint_corners(positions, wxyz, size_m)  # (N, 4, 2)
    centre = np.asarray(positions)[:, None, :2]
    samples = np.concatenate([pts, (pts + np.roll(pts, 1, axis=1)) / 2, centre], axis=1)
    T = pose_matrix(*target_pose)
    rel = samples - T[:2, 3]
    xy = rel @ T[:2, :2]  # into the target frame (upright target)
    step = axis[1] - axis[0]
    idx = np.clip(np.rint((xy - axis[0]) / step).astype(int), 0, len(axis) - 1)
    z = heights[idx[..., 0], idx[..., 1]].max(axis=1)
    return T[2, 3] + z


def sample_grasps(
    obj: SceneObject, params: ParticleParams, rng: np.random.Generator, *, upright: bool = True
) -> tuple[Array, Array, Array]:
    """Grasp candidates for `obj`: object-from-TCP (N, 4, 4), widths (N,) m, scores (N,).
    Top-down grasps (both finger orders) for upright objects narrow enough, plus antipodal
    grasps on the collision mesh (the only kind for an object resting tilted)."""
    mats, widths, scores = [], [], []
    size = np.asarray(obj.size_m, dtype=np.float64)
    axis, heights = top_surface(obj)
    mid = len(axis) // 2
    # Top-down grasps assume the object fills its box under the centre (a block, a can);
    # a curved banana's box centre can be empty, so it gets mesh grasps only.
    solid_centre = heights[mid - 1 : mid + 1, mid - 1 : mid + 1].min() > size[2] * 0.25
    if upright and solid_centre and min(size[0], size[1]) <= params.max_grasp_width_m:
        top = top_down_grasps(
            size,
            params.top_down_yaws,
            max_width_m=params.max_grasp_width_m,
            depth_fraction=params.top_down_depth_fraction,
        )
        if len(top):
            m = grasp_matrices(top)
            flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # the same grasp, fingers swapped
            mats += [m, m @ flip]
            widths += [top.widths, top.widths]
            scores += [top.scores, top.scores]
    antipodal = sample_antipodal_grasps(
        object_collision_mesh(obj),
        n=params.antipodal_points,
        rng=rng,
        max_width_m=params.max_grasp_width_m,
        rotations_per_pair=4,
    )
    if len(antipodal):
        m = grasp_matrices(antipodal)
        # The TCP sits between the fingertips: a grasp near the top edge holds by a sliver
        # of finger pad and slips in transport, so depth below the top counts.
        below_top = size[2] / 2 - m[:, 2, 3]
        deep = below_top >= params.min_grasp_depth_m
        depth_score = np.clip(1.0 - np.abs(m[:, 2, 3]) / (size[2] / 2), 0.0, 1.0)
        mats.append(m[deep])
        widths.append(antipodal.widths[deep])
        scores.append((0.8 * antipodal.scores * (0.5 + 0.5 * depth_score))[deep])
    if not mats:
        return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)
    return np.concatenate(mats), np.concatenate(widths), np.concatenate(scores)


def scene_boxes(
    scene: SceneDescription,
    poses: Mapping[str, Pose],
    types: Mapping[str, frozenset[str]],
    *,
    exclude: Sequence[str] = (),
) -> Boxes:
    """Obstacle boxes of the support and every object not in `exclude` at `poses`:
    containers as a floor and four walls, anything else as its extents box."""
    names, mats, halves = [], [], []
    sup = scene.support
    m = np.eye(4)
    m[:3, 3] = [sup.center_xy[0], sup.center_xy[1], sup.top_z - sup.size_m[2] / 2]
    names.append(sup.name)
    mats.append(m)
    halves.append(np.asarray(sup.size_m) / 2)
    for obj in scene.objects:
        if obj.name in exclude or obj.name not in poses:
            continue
        world = pose_matrix(*poses[obj.name])
        h = np.asarray(obj.size_m, dtype=np.float64) / 2
        if "container" not in types.get(obj.name, ()):
            names.append(obj.name)
            mats.append(world)
            halves.append(h)
            continue
        w = WALL_M / 2
        slabs = [
            ((0, 0, -h[2] + w), (h[0], h[1], w)),
            ((h[0] - w, 0, 0), (w, h[1], h[2])),
            ((-h[0] + w, 0, 0), (w, h[1], h[2])),
            ((0, h[1] - w, 0), (h[0], w, h[2])),
            ((0, -h[1] + w, 0), (h[0], w, h[2])),
        ]
        for offset, half in slabs:
            local = np.eye(4)
            local[:3, 3] = offset
            names.append(obj.name)
            mats.append(world @ local)
            halves.append(np.asarray(half))
    return Boxes(tuple(names), np.asarray(mats), np.asarray(halves))


def _rolls(obj: SceneObject) -> bool:
    """Round with a square footprint (a peach, a ball): it rolls; a banana does not."""
    return is_rounded(obj) and abs(obj.size_m[0] - obj.size_m[1]) < 0.01


def body_at(obj: SceneObject, pose: Pose) -> BodyState:
    return body(pose[0], obj.size_m, pose[1])


def footprint_corners(positions: Array, wxyz: Array, size_m) -> Array:
    """(N, 4, 2) corners of upright objects' rotated footprints (extents size_m)."""
    yaw = yaw_of(np.asarray(wxyz))
    c, s = np.cos(yaw), np.sin(yaw)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.asarray(size_m[:2]) / 2
    rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)  # (N, 2, 2) row form
    return np.asarray(positions)[:, None, :2] + half[None] @ rot


def footprints_overlap(a: Array, b: Array) -> npt.NDArray[np.bool_]:
    """(N,) whether footprint a[i] (4, 2) overlaps b[i] (separating axis test); a or b
    may be a single (4, 2) footprint broadcast against the other."""
    a, b = np.broadcast_arrays(np.asarray(a), np.asarray(b))
    overlap = np.ones(a.shape[0], dtype=bool)
    for poly in (a, b):
        for i in range(4):
            edge = poly[:, (i + 1) % 4] - poly[:, i]
            axis = np.stack([-edge[:, 1], edge[:, 0]], -1)[:, None, :]
            pa, pb = (a * axis).sum(-1), (b * axis).sum(-1)
            overlap &= ~((pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1)))
    return overlap


def diverse_first(ranked: list[int], keys: list[tuple], n: int) -> list[int]:
    """Up to n of `ranked` (best first): the best of each distinct key first, then the
    rest in rank order. Near-identical particles share a grasp and fail the exact checks
    together, so the fallbacks should differ in what they grasp."""
    seen: set[tuple] = set()
    first, rest = [], []
    for k, key in zip(ranked, keys, strict=True):
        (rest if key in seen else first).append(k)
        seen.add(key)
    return (first + rest)[:n]


def combine_manipulations(
    manips: Sequence[Manipulation],
    ok: Sequence[list[int]],
    costs: Sequence[list[float]],
    corners: Sequence[Array],
    *,
    beam: int,
) -> list[tuple[tuple[int, ...], float]]:
    """Beam search over per-manipulation particle choices: ok[i] the particles whose
    configurations for manipulation i satisfy it, costs[i][k] that part's cost, corners[i]
    (P, 4, 2) the footprint of its placement. A combination picks one particle per
    manipulation such that objects placed on the same target do not overlap; returns up to
    `beam` (particle per manipulation, summed cost), cheapest first."""
    partial: list[tuple[tuple[int, ...], float]] = [((), 0.0)]
    for i, m in enumerate(manips):
        mine = sorted(ok[i], key=lambda k: costs[i][k])[:beam]
        earlier = [j for j in range(i) if manips[j].target == m.target]
        grown = []
        for ks, total in partial:
            if earlier and mine:
                mine_corners = corners[i][mine]
                clear = np.ones(len(mine), dtype=bool)
                for j in earlier:
                    placed = np.repeat(corners[j][ks[j]][None], len(mine), axis=0)
                    clear &= ~footprints_overlap(mine_corners, placed)
                options = [k for k, c in zip(mine, clear, strict=True) if c]
            else:
                options = mine
            grown.extend(((*ks, k), total + costs[i][k]) for k in options)
        grown.sort(key=lambda item: item[1])
        partial = grown[:beam]
        if not partial:
            return []
    return partial


class ParticleOptimiser:
    """Solves skeletons for one robot. Holds the batched kinematics, the link spheres and
    the joint limits; solve() is called once per episode."""

    def __init__(
        self,
        kinematics: RobotKinematics,
        spheres: LinkSpheres,
        joint_limits: Array,
        params: ParticleParams = ParticleParams(),
        *,
        hand_links: Sequence[str] = (),
    ) -> None:
        self.kin = kinematics
        self.spheres = spheres
        self.params = params
        self.limits = torch.as_tensor(joint_limits, dtype=kinematics.dtype)
        self.home = torch.as_tensor(kinematics.config.home, dtype=kinematics.dtype)
        hand = set(hand_links)
        self._hand_mask = torch.tensor([link in hand for link in spheres.links])
        self._radii = torch.as_tensor(spheres.radii, dtype=kinematics.dtype)

    # --- the solve ------------------------------------------------------------------------

    def solve(
        self,
        skeleton: Skeleton,
        scene: SceneDescription,
        poses: Mapping[str, Pose],
        types: Mapping[str, frozenset[str]],
        rng: np.random.Generator,
    ) -> SkeletonSolution:
        """Particles for `skeleton` with objects at `poses` (name -> (position, wxyz),
        robot base frame). Infeasibility is a result with a reason and violation counts."""
        t0 = time.perf_counter()
        prm = self.params
        found = skeleton_manipulations(skeleton, types)
        if isinstance(found, str):
            return self._fail((), found, t0)
        manips = found
        if not manips:
            return self._fail(manips, "the skeleton has no pick-and-place to solve", t0)
        P = prm.particles
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        per: list[dict] = []
        for m in manips:
            obj = scene.object(m.obj)
            world_obj = pose_matrix(*poses[m.obj])
            upright = world_obj[2, 2] > math.cos(math.radians(prm.upright_tilt_deg))
            mats, widths, scores = sample_grasps(obj, prm, rng, upright=upright)
            tcp_world = world_obj[None] @ mats
            # Fingers must stay above the support and approach from above the horizon.
            ok = (tcp_world[:, 2, 3] > scene.support.top_z + prm.min_tcp_height_m) & (
                tcp_world[:, 2, 2] < -0.2
            )
            if not ok.any():
                return self._fail(manips, f"no grasp of {m.obj} approaches from above", t0)
            mats, widths, scores = mats[ok], widths[ok], scores[ok]
            target = body_at(scene.object(m.target), poses[m.target])
            placements = sample_placements(
                obj.size_m,
                target,
                n=P,
                rng=rng,
                kind=m.kind,
                # Round things roll: keep them well inside the target's footprint.
                margin_m=prm.placement_margin_m
                + (WALL_M if m.kind == "in" else 0.0)
                + (prm.rounded_margin_m if _rolls(obj) else 0.0),
                clearance_m=prm.release_clearance_m,
            )
            if len(placements) == 0:
                return self._fail(manips, f"{m.obj} does not fit {m.kind} {m.target}", t0)
            # Rest on the target's real top surface (a bowl's floor curves up to its walls).
            bottom = rest_heights(
                scene.object(m.target),
                poses[m.target],
                placements.positions,
                placements.orientations_wxyz,
                obj.size_m,
            )
            placements.positions[:, 2] = bottom + obj.size_m[2] / 2 + prm.release_clearance_m
            weights = scores / scores.sum() if scores.sum() > 0 else None
            g = rng.choice(len(mats), size=P, p=weights)
            pl = rng.integers(len(placements), size=P)
            pool = np.stack(
                [
                    pose_matrix(placements.positions[i], placements.orientations_wxyz[i])
                    for i in range(len(placements))
                ]
            )
            pool_corners = footprint_corners(
                placements.positions, placements.orientations_wxyz, obj.size_m
            )
            place_world = pool[pl]
            per.append(
                {
                    "g": g,
                    "grasp": mats[g],
                    "width": widths[g],
                    "score": scores[g],
                    "pick_T": world_obj[None] @ mats[g],
                    "place_obj": place_world,
                    "place_T": place_world @ mats[g],
                    "pool": pool,
                    "pool_corners": pool_corners,
                    "corners": pool_corners[pl],
                    "pl": pl,
                }
            )
        # Two objects placed on one target: each particle's later placement is redrawn
        # from the pool until its footprint clears the earlier ones (else it is dropped).
        valid = np.ones(P, dtype=bool)
        for i, a in enumerate(manips):
            earlier = [j for j in range(i) if manips[j].target == a.target]
            if not earlier:
                continue
            pool, pool_corners = per[i]["pool"], per[i]["pool_corners"]
            tries = 24
            draw = np.concatenate(
                [per[i]["pl"][:, None], rng.integers(len(pool), size=(P, tries - 1))],
                axis=1,
            )  # the particle's own draw first
            clear = np.ones((P, tries), dtype=bool)
            for j in earlier:
                placed = np.repeat(per[j]["corners"], tries, axis=0)
                clear &= ~footprints_overlap(pool_corners[draw.ravel()], placed).reshape(P, tries)
            valid &= clear.any(axis=1)
            pick = draw[np.arange(P), np.argmax(clear, axis=1)]
            per[i]["place_obj"] = pool[pick]
            per[i]["corners"] = pool_corners[pick]
            per[i]["place_T"] = per[i]["place_obj"] @ per[i]["grasp"]

        targets = np.concatenate(
            [np.stack([d["pick_T"], d["place_T"]], axis=1) for d in per], axis=1
        )  # (P, 2M, 4, 4)
        n_conf = targets.shape[1]
        boxes = [self._boxes_for(scene, poses, types, manips, per, c) for c in range(n_conf)]
        q, iterations = self._descend(
            torch.as_tensor(targets.reshape(-1, 4, 4), dtype=self.kin.dtype), boxes, P, gen
        )
        pos_err, rot_err = self._pose_errors(q, torch.as_tensor(targets.reshape(-1, 4, 4)))
        pen = self._penetration(q, boxes, P)
        lim = self.limits
        in_limits = ((q >= lim[:, 0] - 1e-9) & (q <= lim[:, 1] + 1e-9)).all(dim=1)
        shape = (P, n_conf)
        reach_c = ((pos_err <= prm.position_tol_m) & (rot_err <= prm.rotation_tol_rad)).view(shape)
        coll_c = (pen <= prm.penetration_tol_m).view(shape)
        limit_c = in_limits.view(shape)
        valid_t = torch.as_tensor(valid)
        violations = {
            "reachability": int((~reach_c.all(1)).sum()),
            "collision": int((~coll_c.all(1)).sum()),
            "joint_limits": int((~limit_c.all(1)).sum()),
            "placement_overlap": int((~valid_t).sum()),
        }
        # Each manipulation's two configurations only meet the others through where its
        # object lands, so satisfying parts of different particles combine (the yield is
        # then the worst manipulation's, not the product over manipulations).
        conf_ok = (reach_c & coll_c & limit_c).view(P, len(manips), 2).all(2)
        qv = q.view(P, n_conf, -1)
        home_cost = ((qv - self.home) ** 2).sum(dim=2).view(P, len(manips), 2).sum(2)
        pen_cost = 50.0 * pen.view(P, len(manips), 2).sum(2)
        part_cost = [
            home_cost[:, i]
            + pen_cost[:, i]
            + prm.grasp_weight * torch.as_tensor(1.0 - per[i]["score"])
            for i in range(len(manips))
        ]
        combos = combine_manipulations(
            manips,
            [torch.nonzero(conf_ok[:, i]).flatten().tolist() for i in range(len(manips))],
            [c.tolist() for c in part_cost],
            [d["corners"] for d in per],
            beam=prm.combination_beam,
        )
        n_ok = len(combos)
        if n_ok == 0:
            worst = ", ".join(f"{k} {v}" for k, v in violations.items() if v)
            return SkeletonSolution(
                False,
                manips,
                (),
                0,
                P,
                iterations,
                time.perf_counter() - t0,
                violations,
                f"none of {P} particles satisfied {skeleton}: {worst}",
            )
        grasp_keys = [tuple(int(per[i]["g"][k]) for i, k in enumerate(ks)) for ks, _ in combos]
        order = diverse_first(list(range(n_ok)), grasp_keys, prm.candidates)
        candidates = []
        for r in order:
            ks, total = combos[r]
            choices = tuple(
                ManipulationChoice(
                    obj_from_tcp=per[i]["grasp"][k],
                    grasp_width_m=float(per[i]["width"][k]),
                    placement=matrix_pose(per[i]["place_obj"][k]),
                    q_pick=qv[k, 2 * i].numpy().copy(),
                    q_place=qv[k, 2 * i + 1].numpy().copy(),
                )
                for i, k in enumerate(ks)
            )
            candidates.append(Candidate(choices, total))
        return SkeletonSolution(
            True,
            manips,
            tuple(candidates),
            n_ok,
            P,
            iterations,
            time.perf_counter() - t0,
            violations,
        )

    # --- internals ------------------------------------------------------------------------

    def _fail(self, manips, reason: str, t0: float) -> SkeletonSolution:
        return SkeletonSolution(
            False, tuple(manips), (), 0, 0, 0, time.perf_counter() - t0, {}, reason
        )

    def _boxes_for(self, scene, poses, types, manips, per, conf: int) -> Boxes:
        """Obstacles at configuration `conf` (2i: Pick of manipulation i, 2i+1: its Place)
        of particle 0's layout: objects placed earlier are left out (they sit at
        per-particle placements, which the exact check covers), the manipulated object is
        left out (in the hand or under it)."""
        i = conf // 2
        moved = {m.obj for m in manips[: i + 1]}
        return scene_boxes(scene, poses, types, exclude=sorted(moved))

    def _tcp(self, q: torch.Tensor) -> torch.Tensor:
        return self.kin.tcp_pose(q)

    def _pose_errors(self, q: torch.Tensor, targets: torch.Tensor):
        with torch.no_grad():
            tcp = self._tcp(q)
            pos = torch.linalg.norm(tcp[:, :3, 3] - targets[:, :3, 3], dim=1)
            r = tcp[:, :3, :3].transpose(1, 2) @ targets[:, :3, :3]
            cos = ((r.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)
            return pos, torch.arccos(cos)

    def _error(self, tcp: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """(B, 6) pose error: position (m) and a rotation vector (rad, small-angle)."""
        dp = targets[:, :3, 3] - tcp[:, :3, 3]
        R, Rt = tcp[:, :3, :3], targets[:, :3, :3]
        dr = 0.5 * torch.linalg.cross(R, Rt, dim=1).sum(dim=2)
        return torch.cat([dp, dr], dim=1)

    def _sphere_centres(self, q: torch.Tensor) -> torch.Tensor:
        return self.spheres.world_centres(self.kin.link_poses(q))

    def _penetration(self, q: torch.Tensor, boxes: list[Boxes], P: int) -> torch.Tensor:
        """(P * n_conf,) deepest penetration (m) of each configuration's spheres."""
        with torch.no_grad():
            centres = self._sphere_centres(q).view(P, len(boxes), -1, 3)
            out = torch.zeros(P, len(boxes), dtype=q.dtype)
            for c, b in enumerate(boxes):
                depth = self._conf_penetration(centres[:, c], b)
                out[:, c] = depth.amax(dim=(1, 2)) if depth.numel() else 0.0
            return out.view(-1)

    def _conf_penetration(self, centres: torch.Tensor, boxes: Boxes) -> torch.Tensor:
        depth = sphere_box_penetration(centres, self._radii, boxes)
        if depth.shape[-1] and self._hand_mask.any():
            # The hand closes around the grasped object and works near the support: its
            # contacts with the support are left to the exact check.
            support = torch.tensor([n == boxes.names[0] for n in boxes.names])
            mask = self._hand_mask[:, None] & support[None, :]
            depth = depth.masked_fill(mask[None], 0.0)
        return depth

    def _descend(self, targets: torch.Tensor, boxes: list[Boxes], P: int, gen):
        prm = self.params
        n_conf = len(boxes)
        n = self.limits.shape[0]
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        B = targets.shape[0]
        near_home = torch.rand(P, generator=gen, dtype=targets.dtype) < prm.home_fraction
        noise = torch.randn(P, n_conf, n, generator=gen, dtype=targets.dtype) * prm.init_noise_rad
        uniform = lo + (hi - lo) * torch.rand(P, n_conf, n, generator=gen, dtype=targets.dtype)
        span = torch.clamp(hi - lo, max=2 * math.pi)
        uniform = torch.maximum(torch.minimum(uniform, self.home + span / 2), self.home - span / 2)
        q = torch.where(near_home[:, None, None], self.home + noise, uniform).view(B, n)
        q = torch.maximum(torch.minimum(q, hi), lo)
        eye6 = torch.eye(6, dtype=q.dtype)
        lam2 = prm.damping**2
        it = 0
        for it in range(1, prm.iterations + 1):
            tcp = self._tcp(q)
            e = self._error(tcp, targets)
            J = self.kin.jacobian(q)
            JJt = J @ J.transpose(1, 2) + lam2 * eye6
            dq = (J.transpose(1, 2) @ torch.linalg.solve(JJt, e[..., None]))[..., 0]
            if it % prm.collision_every == 0 or it == prm.iterations:
                grad = self._collision_gradient(q, boxes, P)
                # Move along the collision gradient only where it leaves the TCP in place.
                Jpinv = J.transpose(1, 2) @ torch.linalg.inv(JJt)
                null = torch.eye(n, dtype=q.dtype) - Jpinv @ J
                dq = dq - prm.collision_step * (null @ grad[..., None])[..., 0]
            norm = torch.linalg.norm(dq, dim=1, keepdim=True)
            dq = dq * torch.clamp(prm.step_limit_rad / (norm + 1e-12), max=1.0)
            q = torch.maximum(torch.minimum(q + dq, hi), lo)
            if it % 4 == 0:
                pos, rot = self._pose_errors(q, targets)
                done = (pos <= prm.position_tol_m) & (rot <= prm.rotation_tol_rad)
                per_manipulation = done.view(P, -1, 2).all(2).sum(0)
                if int(per_manipulation.min()) >= prm.enough_satisfied:
                    break
        return q, it

    def _collision_gradient(self, q: torch.Tensor, boxes: list[Boxes], P: int) -> torch.Tensor:
        """d(sum of squared penetrations)/dq, computed only for configurations that
        penetrate something (most do not, and the backward pass dominates the cost)."""
        n_conf = len(boxes)
        grad = torch.zeros_like(q)
        pen = self._penetration(q, boxes, P).view(P, n_conf)
        for c, b in enumerate(boxes):
            rows = torch.nonzero(pen[:, c] > 0).flatten()
            if len(rows) == 0:
                continue
            flat = rows * n_conf + c
            sub = q[flat].detach().requires_grad_(True)
            depth = self._conf_penetration(self._sphere_centres(sub), b)
            (g,) = torch.autograd.grad((depth**2).sum(), sub)
            grad[flat] = g
        return grad


def violation_summary(solutions: Sequence[SkeletonSolution]) -> Counter:
    """Violation counts summed over several solves."""
    out: Counter = Counter()
    for s in solutions:
        out.update(s.violations)
    return out


__all__ = [
    "Candidate",
    "Manipulation",
    "ManipulationChoice",
    "ParticleOptimiser",
    "ParticleParams",
    "SkeletonSolution",
    "grasp_matrices",
    "matrix_pose",
    "object_collision_mesh",
    "sample_grasps",
    "scene_boxes",
    "skeleton_manipulations",
]
