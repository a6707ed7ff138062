"""Asset decomposition of an aligned reconstruction: the robot-free static background, the
robot's per-link splats in link-local frames (posable by FK, mesh fallback where the capture
saw little of a link) and object splats with their collision meshes. Robot base frame, meters."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d
import torch
import trimesh
from scipy.spatial import cKDTree

from services.assets import get_asset
from services.core.geometry import Sim3, invert_rigid, pose_matrix
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription
from services.renderer.compose import (
    FrameComposer,
    RobotRig,
    SceneSplats,
    object_gaussians,
    robot_rig_from_meshes,
)
from services.renderer.gaussians import GaussianSet, subset, transform_gaussians
from services.renderer.ply import read_ply, write_ply
from services.robots import robot_link_meshes
from services.robots.kinematics import RobotKinematics

Array = npt.NDArray[np.float64]
LinkSource = Literal["reconstruction", "mesh"]

# Per-Gaussian labels in DecompositionResult.labels; values >= 0 index rig_links.
LABEL_BACKGROUND = -1
LABEL_OUTLIER = -2
LABEL_IN_OBJECT = -3
LABEL_NEAR_ROBOT = -4  # removed from the background but captured by no link

MANIFEST_NAME = "decomposition.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class DecomposeParams:
    """How an aligned splat (robot base frame, meters) is split into assets.

    robot_margin_m: a Gaussian whose mean is closer than this plus its extent term to the
        posed robot surface (or inside a link) leaves the background.
    link_capture_m: closer than this plus the extent term, it becomes a splat of its nearest
        link (<= robot_margin_m, so captured Gaussians are always out of the background);
        between the two bands it is dropped, so table or object Gaussians touching the arm
        neither stay in the background nor thicken a link (alignment is good to ~5 mm).
    extent_sigmas / max_extent_m: the extent term is extent_sigmas x the Gaussian's largest
        std (meters), capped at max_extent_m so large background blobs near the arm (table,
        wall) are not cut out wholesale.
    capture_extent_sigmas: the same term for link_capture_m, except within max_extent_m of
        the support's top, where a Gaussian joins a link by its mean alone. Measured on the
        demo splat re-posed at a new configuration against pybullet's per-link segmentation:
        with the extent term everywhere the base link took the table's large blobs around
        its foot (IoU 0.67 / 0.68, fixed / side camera); by the mean alone everywhere the
        base reached 0.89 / 0.90 but the small links thinned (link6 0.92 -> 0.84).
    inside_rays: odd number of rays voting whether a point is inside a watertight link mesh.
    min_link_gaussians / min_link_coverage / coverage_radius_m: a link keeps its
        reconstructed splat only with at least that many Gaussians and when that share of its
        mesh-fallback surface samples has a captured Gaussian within coverage_radius_m;
        otherwise its splat comes from the mesh fallback, whole (a link seen from one side
        shows about half its surface; joint neighbours' Gaussians give an unseen one 5-30 %).
    object_margin_m: growth of each movable object's initial box (object frame sides and top)
        inside which Gaussians are removed; object_floor_clearance_m keeps the support's top
        surface under the object (only Gaussians that high above the object's bottom go).
    workspace_radius_m: Gaussians farther than this from the robot base origin are outliers
        (keep it beyond everything the deployment cameras see).
    near_robot_report_m: the distance of the reported background_near_robot_fraction (the
        acceptance's 1 cm).
    capture_gripper_opening: the gripper during the capture, 0 closed .. 1 open.
    link_spacing_m / hand_spacing_m / object_spacing_m: mesh sampling of the fallback rig and
        of the object splats (meters); seed: their sampling seed.
    """

    robot_margin_m: float = 0.01
    link_capture_m: float = 0.006
    extent_sigmas: float = 1.0
    max_extent_m: float = 0.02
    capture_extent_sigmas: float = 1.0
    inside_rays: int = 3
    min_link_gaussians: int = 30
    min_link_coverage: float = 0.4
    coverage_radius_m: float = 0.01
    object_margin_m: float = 0.005
    object_floor_clearance_m: float = 0.003
    workspace_radius_m: float = 3.0
    near_robot_report_m: float = 0.01
    capture_gripper_opening: float = 1.0
    link_spacing_m: float = 0.004
    hand_spacing_m: float = 0.0015
    object_spacing_m: float = 0.004
    seed: int = 0

    def __post_init__(self) -> None:
        positive = (
            "robot_margin_m", "link_capture_m", "max_extent_m", "coverage_radius_m",
            "workspace_radius_m", "near_robot_report_m", "link_spacing_m", "hand_spacing_m",
            "object_spacing_m",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"DecomposeParams.{name} must be positive, got {value}")
        for name in (
            "extent_sigmas", "capture_extent_sigmas", "object_margin_m", "object_floor_clearance_m"
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"DecomposeParams.{name} must be >= 0, got {value}")
        if self.link_capture_m > self.robot_margin_m:
            raise ValueError(
                f"DecomposeParams.link_capture_m ({self.link_capture_m}) must not exceed "
                f"robot_margin_m ({self.robot_margin_m}): a captured Gaussian would stay in the "
                "background too"
            )
        if self.inside_rays < 1 or self.inside_rays % 2 == 0:
            raise ValueError(f"DecomposeParams.inside_rays must be odd, got {self.inside_rays}")
        if self.min_link_gaussians < 0:
            raise ValueError("DecomposeParams.min_link_gaussians must be >= 0")
        if not 0.0 <= self.min_link_coverage <= 1.0:
            raise ValueError("DecomposeParams.min_link_coverage must be in [0, 1]")
        if not 0.0 <= self.capture_gripper_opening <= 1.0:
            raise ValueError("DecomposeParams.capture_gripper_opening must be in [0, 1]")


@dataclass(frozen=True)
class DecompositionStats:
    """Counts of Gaussians (each one counted once, first reason wins in this order:
    outlier, near robot, inside an object box) and the robot-free check.

    per_link: Gaussians the reconstruction gave each link; link_coverage: share of each
    link's fallback surface samples with a captured Gaussian within coverage_radius_m.
    removed_near_robot counts every Gaussian taken out for the robot, captured or dropped.
    background_near_robot_fraction: background Gaussians whose mean is within
    near_robot_m (meters) of the posed robot surface (or inside it), over the background.
    """

    total: int
    background: int
    removed_outliers: int
    removed_near_robot: int
    captured_by_links: int
    removed_in_objects: int
    per_link: dict[str, int]
    link_coverage: dict[str, float]
    background_near_robot_fraction: float
    near_robot_m: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ObjectCollision:
    """An object's collision geometry: the asset's convex pieces (asset frame, native size)
    and the per-axis scale (3,) that gives them the object's metric size_m."""

    asset: str
    size_m: tuple[float, float, float]
    scale: tuple[float, float, float]
    meshes: tuple[Path, ...]


@dataclass(frozen=True, eq=False)
class DecompositionResult:
    """The assets of one scene. background: robot base frame, meters; rig: per-link
    Gaussians in each link's own (URDF) frame; objects: each object's Gaussians in its own
    frame at its metric size. link_sources says, per link, whether its splat came from the
    reconstruction or the mesh fallback. labels (N,) int: per input Gaussian, a LABEL_*
    value or the index into rig_links of the link that captured it."""

    background: GaussianSet
    rig: RobotRig
    objects: dict[str, GaussianSet]
    object_collision: dict[str, ObjectCollision]
    stats: DecompositionStats
    link_sources: dict[str, LinkSource]
    rig_links: tuple[str, ...]
    labels: npt.NDArray[np.int64]
    capture_joints: tuple[float, ...]
    params: DecomposeParams

    def scene_splats(self) -> SceneSplats:
        return SceneSplats(background=self.background, rig=self.rig, objects=self.objects)


def bake_alignment(g: GaussianSet, robot_base_from_sfm: Sim3) -> GaussianSet:
    """A trained splat (SfM frame, arbitrary units) in the robot base frame (meters): means,
    orientations, sizes (log scales + log s) and SH colour moved by x -> s R x + t."""
    rigid = np.eye(4)
    rigid[:3, :3] = robot_base_from_sfm.rotation
    rigid[:3, 3] = robot_base_from_sfm.translation
    return transform_gaussians(g, rigid, scale=robot_base_from_sfm.scale)


class PosedLinkMeshes:
    """Every visual mesh of a robot posed at one configuration (robot base frame, meters),
    answering, per query point, the distance to the nearest mesh, that mesh's link and
    whether the point lies inside a watertight mesh (open3d Embree scenes)."""

    def __init__(self, robot: RobotConfig, base_from_link: Mapping[str, Array]) -> None:
        self.links: list[str] = []
        self.vertices: list[Array] = []
        self.faces: list[npt.NDArray[np.int64]] = []
        self.watertight: list[bool] = []
        for part in robot_link_meshes(robot):
            mesh = trimesh.load(part.path, force="mesh")
            pose = base_from_link[part.link] @ part.link_T_visual
            v = np.asarray(mesh.vertices, dtype=np.float64) * np.asarray(part.scale)
            self.links.append(part.link)
            self.vertices.append(v @ pose[:3, :3].T + pose[:3, 3])
            self.faces.append(np.asarray(mesh.faces, dtype=np.int64))
            self.watertight.append(bool(mesh.is_watertight))

    def query(
        self, points: npt.ArrayLike, *, inside_rays: int = 3
    ) -> tuple[Array, npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """For points (N, 3): (distance (N,) meters, 0 inside a mesh; index (N,) into
        self.links of the nearest mesh, or of the mesh containing the point; inside (N,))."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(p)
        if n == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
        scene = o3d.t.geometry.RaycastingScene()
        mesh_of_geometry = {}
        for i, (v, f) in enumerate(zip(self.vertices, self.faces, strict=True)):
            gid = scene.add_triangles(
                o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32))
            )
            mesh_of_geometry[int(gid)] = i
        # Embree is float32: ~0.1 um at the robot's 1 m scale, far below any margin here.
        answer = scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
        distance = np.linalg.norm(answer["points"].numpy().astype(np.float64) - p, axis=1)
        lookup = np.zeros(max(mesh_of_geometry) + 1, dtype=np.int64)
        for gid, i in mesh_of_geometry.items():
            lookup[gid] = i
        index = lookup[answer["geometry_ids"].numpy().astype(np.int64)]
        inside = np.zeros(n, dtype=bool)
        # Ray parity needs a closed surface and one mesh per scene (the links overlap at the
        # joints, where two crossings would cancel); open meshes rely on distance alone.
        for i, (v, f) in enumerate(zip(self.vertices, self.faces, strict=True)):
            if not self.watertight[i]:
                continue
            lo, hi = v.min(axis=0), v.max(axis=0)
            cand = np.flatnonzero(((p >= lo) & (p <= hi)).all(axis=1) & ~inside)
            if len(cand) == 0:
                continue
            one = o3d.t.geometry.RaycastingScene()
            one.add_triangles(
                o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32))
            )
            occupied = (
                one.compute_occupancy(
                    o3d.core.Tensor(p[cand].astype(np.float32)), nsamples=inside_rays
                ).numpy()
                > 0.5
            )
            hit = cand[occupied]
            inside[hit] = True
            index[hit] = i
        distance[inside] = 0.0
        return distance, index, inside


def capture_link_poses(
    robot: RobotConfig,
    joints: Sequence[float],
    gripper_opening: float = 1.0,
    base_pose: Array | None = None,
) -> dict[str, Array]:
    """link -> base_from_link 4x4 (robot base frame, meters) by FK at arm joints (radians,
    robot.arm_joints order) and a gripper opening (0 closed .. 1 open), then base_pose (the
    base link's pose in the robot base frame; identity by default)."""
    if len(joints) != len(robot.arm_joints):
        raise ValueError(
            f"{robot.name} has {len(robot.arm_joints)} arm joints, got {len(joints)} values"
        )
    poses = RobotKinematics(robot).link_poses(
        torch.tensor([list(joints)], dtype=torch.float64),
        torch.tensor([robot.gripper_positions(gripper_opening)], dtype=torch.float64),
    )
    base = np.eye(4) if base_pose is None else np.asarray(base_pose, dtype=np.float64)
    return {name: base @ t[0].numpy() for name, t in poses.items()}


def _inside_object_boxes(points: Array, scene: SceneDescription, params: DecomposeParams):
    """(N,) bool: inside a movable object's initial box, grown by object_margin_m, and above
    its bottom by object_floor_clearance_m (so the support surface under it stays)."""
    inside = np.zeros(len(points), dtype=bool)
    for obj in scene.objects:
        if not obj.movable:
            continue
        pose = pose_matrix(obj.initial_pose.position, obj.initial_pose.orientation_wxyz)
        local = (points - pose[:3, 3]) @ pose[:3, :3]
        half = np.asarray(obj.size_m, dtype=np.float64) / 2 + params.object_margin_m
        bottom = pose[2, 3] - float(np.abs(pose[2, :3]) @ (np.asarray(obj.size_m) / 2))
        inside |= (np.abs(local) <= half).all(axis=1) & (
            points[:, 2] > bottom + params.object_floor_clearance_m
        )
    return inside


def _coverage(link_means: torch.Tensor, fallback_means: torch.Tensor, radius: float) -> float:
    """Share of fallback surface samples (link frame) with a captured mean within radius."""
    if len(link_means) == 0 or len(fallback_means) == 0:
        return 0.0
    tree = cKDTree(link_means.double().numpy())
    d, _ = tree.query(fallback_means.double().numpy(), k=1, distance_upper_bound=radius)
    return float(np.isfinite(d).mean())


def decompose_scene(
    g_base: GaussianSet,
    robot: RobotConfig,
    capture_joints: Sequence[float],
    scene: SceneDescription,
    params: DecomposeParams | None = None,
) -> DecompositionResult:
    """Split an aligned splat (robot base frame, meters; see bake_alignment) into assets.

    The robot's visual meshes are posed by FK at capture_joints (radians, arm_joints order;
    gripper at params.capture_gripper_opening; the scene's robot base pose) and every
    Gaussian mean is measured against them with open3d's closest-point and occupancy queries
    (exact triangle distances, not a point-sample approximation). Far outliers, Gaussians
    near or inside the robot and Gaussians inside the movable objects' initial boxes leave
    the background; those near a link become that link's splat in its own frame
    (base_from_link^-1 at the capture joints), and links with too little of it come from
    the mesh fallback (robot_rig_from_meshes). Objects get object_gaussians at their metric
    size and their asset's collision meshes with the scale for that size.
    """
    params = params or DecomposeParams()
    g = g_base.detach().to("cpu")
    base = scene.robot.base_pose
    base_pose = pose_matrix(base.position, base.orientation_wxyz)
    link_poses = capture_link_poses(
        robot, capture_joints, params.capture_gripper_opening, base_pose=base_pose
    )
    fallback = robot_rig_from_meshes(
        robot, spacing_m=params.link_spacing_m, hand_spacing_m=params.hand_spacing_m,
        seed=params.seed,
    )  # fmt: skip
    rig_links = tuple(fallback.links)
    labelled = _label_gaussians(g, robot, link_poses, base_pose, rig_links, scene, params)
    labels, distance = labelled.labels, labelled.distance
    background_mask = labels == LABEL_BACKGROUND
    links, sources, per_link, coverage = _link_splats(
        g, labels, rig_links, link_poses, fallback, params
    )
    objects, collision = _object_assets(scene, params)

    background_count = int(background_mask.sum())
    near_in_background = int((distance[background_mask] < params.near_robot_report_m).sum())
    stats = DecompositionStats(
        total=len(g),
        background=background_count,
        removed_outliers=int(labelled.outlier.sum()),
        removed_near_robot=int(labelled.near_robot.sum()),
        captured_by_links=int(labelled.captured.sum()),
        removed_in_objects=int(labelled.in_object.sum()),
        per_link=per_link,
        link_coverage=coverage,
        background_near_robot_fraction=near_in_background / max(background_count, 1),
        near_robot_m=params.near_robot_report_m,
    )
    return DecompositionResult(
        background=subset(g, torch.from_numpy(background_mask)),
        rig=RobotRig(links),
        objects=objects,
        object_collision=collision,
        stats=stats,
        link_sources=sources,
        rig_links=rig_links,
        labels=labels,
        capture_joints=tuple(float(v) for v in capture_joints),
        params=params,
    )


@dataclass(frozen=True)
class _Labelled:
    """Per input Gaussian: its label (LABEL_* or a rig link index), its distance to the posed
    robot (meters; inf for outliers) and the masks the labels were made from."""

    labels: npt.NDArray[np.int64]
    distance: npt.NDArray[np.float64]
    outlier: npt.NDArray[np.bool_]
    near_robot: npt.NDArray[np.bool_]
    captured: npt.NDArray[np.bool_]
    in_object: npt.NDArray[np.bool_]


def _label_gaussians(
    g: GaussianSet,
    robot: RobotConfig,
    link_poses: dict[str, Array],
    base_pose: Array,
    rig_links: tuple[str, ...],
    scene: SceneDescription,
    params: DecomposeParams,
) -> _Labelled:
    """Outliers (non-finite or beyond the workspace radius), Gaussians near the posed robot
    (mean distance within the margin plus their extent), those a link captures, those inside
    the movable objects' initial boxes, and the background that is left."""
    n = len(g)
    means = g.means.double().numpy()
    finite = np.isfinite(means).all(axis=1) & torch.isfinite(g.log_scales).all(dim=1).numpy()
    origin = base_pose[:3, 3]
    with np.errstate(invalid="ignore"):
        in_reach = np.linalg.norm(means - origin, axis=1) <= params.workspace_radius_m
    outlier = ~(finite & in_reach)
    valid = np.flatnonzero(~outlier)

    surfaces = PosedLinkMeshes(robot, link_poses)
    distance = np.full(n, np.inf)
    nearest = np.full(n, -1, dtype=np.int64)
    distance[valid], mesh_index, _ = surfaces.query(means[valid], inside_rays=params.inside_rays)
    link_index = np.asarray([rig_links.index(name) for name in surfaces.links], dtype=np.int64)
    nearest[valid] = link_index[mesh_index]

    sigma_max = np.exp(g.log_scales.double().numpy().max(axis=1, initial=-np.inf))
    extent = np.minimum(params.extent_sigmas * np.nan_to_num(sigma_max), params.max_extent_m)
    near_robot = ~outlier & (distance < params.robot_margin_m + extent)
    capture_extent = np.minimum(
        params.capture_extent_sigmas * np.nan_to_num(sigma_max), params.max_extent_m
    )
    # Near the support the blobs are the table's: there a Gaussian joins a link (the base)
    # by its mean alone.
    low = np.nan_to_num(means[:, 2], nan=np.inf) < scene.support.top_z + params.max_extent_m
    capture_extent[low] = 0.0
    captured = near_robot & (distance < params.link_capture_m + capture_extent)
    in_object = ~outlier & ~near_robot & _inside_object_boxes(np.nan_to_num(means), scene, params)

    labels = np.full(n, LABEL_BACKGROUND, dtype=np.int64)
    labels[outlier] = LABEL_OUTLIER
    labels[near_robot] = LABEL_NEAR_ROBOT
    labels[captured] = nearest[captured]
    labels[in_object] = LABEL_IN_OBJECT
    return _Labelled(labels, distance, outlier, near_robot, captured, in_object)


def _link_splats(
    g: GaussianSet,
    labels: npt.NDArray[np.int64],
    rig_links: tuple[str, ...],
    link_poses: dict[str, Array],
    fallback: RobotRig,
    params: DecomposeParams,
) -> tuple[dict[str, GaussianSet], dict[str, LinkSource], dict[str, int], dict[str, float]]:
    """Each link's splat in its own frame: the Gaussians it captured when there are enough
    and they cover its mesh, else the mesh fallback; (links, sources, counts, coverage)."""
    links: dict[str, GaussianSet] = {}
    sources: dict[str, LinkSource] = {}
    per_link: dict[str, int] = {}
    coverage: dict[str, float] = {}
    for k, name in enumerate(rig_links):
        mask = labels == k
        local = transform_gaussians(
            subset(g, torch.from_numpy(mask)), invert_rigid(link_poses[name])
        )
        per_link[name] = int(mask.sum())
        coverage[name] = _coverage(
            local.means, fallback.links[name].means, params.coverage_radius_m
        )
        enough = per_link[name] >= max(params.min_link_gaussians, 1)
        if enough and coverage[name] >= params.min_link_coverage:
            links[name], sources[name] = local, "reconstruction"
        else:
            links[name], sources[name] = fallback.links[name], "mesh"
    return links, sources, per_link, coverage


def _object_assets(
    scene: SceneDescription, params: DecomposeParams
) -> tuple[dict[str, GaussianSet], dict[str, ObjectCollision]]:
    """Each movable object's Gaussians at its metric size and its collision meshes."""
    objects: dict[str, GaussianSet] = {}
    collision: dict[str, ObjectCollision] = {}
    for i, obj in enumerate(scene.objects):
        objects[obj.name] = object_gaussians(
            obj, spacing_m=params.object_spacing_m, seed=params.seed + i
        )
        asset = get_asset(obj.asset)
        collision[obj.name] = ObjectCollision(
            asset=obj.asset,
            size_m=tuple(float(v) for v in obj.size_m),
            scale=tuple(float(v) for v in asset.scale_for(obj.size_m)),
            meshes=tuple(asset.collision_meshes),
        )
    return objects, collision


def render_capture_view(
    splats, robot: RobotConfig, manifest, still_rgb: npt.NDArray[np.uint8]
) -> tuple[float, npt.NDArray[np.uint8]]:
    """(PSNR in dB, rendered image) of the decomposed scene (`splats`: SceneSplats) seen by
    the fixed camera at the capture-time joints (background + robot, gripper open), against
    the fixed camera's still (H, W, 3 uint8, taken at those joints). The movable objects are
    left out: the capture shows the static workspace (they are placed per episode)."""
    h, w = still_rgb.shape[:2]
    composer = FrameComposer(splats, robot, manifest.cameras, size=(w, h), backend="numba")
    front, _ = composer.render_frame(manifest.robot.capture_joint_positions, 1.0, {})
    mse = float(np.mean((front / 255.0 - still_rgb / 255.0) ** 2))
    return round(10.0 * math.log10(1.0 / max(mse, 1e-12)), 2), front


def _file_stem(name: str, taken: set[str]) -> str:
    """A file name for a link or object name (URDF link names may hold any character)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "unnamed"
    candidate, k = stem, 1
    while candidate in taken:
        candidate, k = f"{stem}_{k}", k + 1
    taken.add(candidate)
    return candidate


def save_decomposition(result: DecompositionResult, out_dir: str | Path) -> Path:
    """Write the assets under out_dir: background.ply (robot base frame), links/{link}.ply
    (link frame), objects/{name}.ply (object frame, metric), objects/{name}/collision_KK.obj
    (the collision pieces scaled to the object's metric size, object frame) and
    decomposition.json (frames, units, link sources, stats, params). Returns the JSON path."""
    out = Path(out_dir)
    (out / "links").mkdir(parents=True, exist_ok=True)
    (out / "objects").mkdir(parents=True, exist_ok=True)
    write_ply(result.background, out / "background.ply")
    links, taken = {}, set()
    for name, g in result.rig.links.items():
        rel = f"links/{_file_stem(name, taken)}.ply"
        write_ply(g, out / rel)
        links[name] = {
            "splats": rel,
            "source": result.link_sources[name],
            "reconstructed_gaussians": result.stats.per_link.get(name, 0),
            "coverage": result.stats.link_coverage.get(name, 0.0),
        }
    objects, taken = {}, set()
    for name, g in result.objects.items():
        stem = _file_stem(name, taken)
        write_ply(g, out / f"objects/{stem}.ply")
        entry: dict[str, Any] = {"splats": f"objects/{stem}.ply"}
        col = result.object_collision.get(name)
        if col is not None:
            (out / "objects" / stem).mkdir(exist_ok=True)
            scaled = []
            for k, path in enumerate(col.meshes):
                mesh = trimesh.load(path, force="mesh")
                mesh.apply_scale(col.scale)
                rel = f"objects/{stem}/collision_{k:02d}.obj"
                mesh.export(out / rel)
                scaled.append(rel)
            # No worker paths in the published document: the asset's pieces are named by
            # their cache folder (<asset>-<hash>/piece.obj), a mesh-file asset by its name.
            is_file = "/" in col.asset or "\\" in col.asset
            entry.update(
                asset=Path(col.asset).name if is_file else col.asset,
                size_m=list(col.size_m),
                collision_scale=list(col.scale),
                collision_meshes=scaled,
                asset_collision_meshes=[f"{p.parent.name}/{p.name}" for p in map(Path, col.meshes)],
            )
        objects[name] = entry
    doc = {
        "version": FORMAT_VERSION,
        "frames": {
            "background": "robot base frame",
            "links": "each link's own URDF frame; base_from_link by FK poses it",
            "objects": "each object's own frame (asset frame scaled to size_m)",
        },
        "units": "meters",
        "quaternions": "wxyz",
        "background": "background.ply",
        "links": links,
        "objects": objects,
        "capture_joints": list(result.capture_joints),
        "stats": result.stats.to_dict(),
        "params": asdict(result.params),
    }
    path = out / MANIFEST_NAME
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_decomposition(out_dir: str | Path) -> SceneSplats:
    """The SceneSplats a save_decomposition wrote (background in the robot base frame, links
    in link frames, objects in object frames; meters). Raises FileNotFoundError naming the
    missing file."""
    out = Path(out_dir)
    path = out / MANIFEST_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no {MANIFEST_NAME} in {out}: not a saved decomposition")
    doc = json.loads(path.read_text())
    if doc.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {doc.get('version')}, need {FORMAT_VERSION}")

    def ply(rel: str) -> GaussianSet:
        file = out / rel
        if not file.is_file():
            raise FileNotFoundError(f"{path} names {rel}, which is missing")
        return read_ply(file)

    return SceneSplats(
        background=ply(doc["background"]),
        rig=RobotRig({name: ply(e["splats"]) for name, e in doc["links"].items()}),
        objects={name: ply(e["splats"]) for name, e in doc["objects"].items()},
    )


__all__ = [
    "LABEL_BACKGROUND",
    "LABEL_IN_OBJECT",
    "LABEL_NEAR_ROBOT",
    "LABEL_OUTLIER",
    "DecomposeParams",
    "DecompositionResult",
    "DecompositionStats",
    "ObjectCollision",
    "PosedLinkMeshes",
    "bake_alignment",
    "capture_link_poses",
    "decompose_scene",
    "load_decomposition",
    "save_decomposition",
]
