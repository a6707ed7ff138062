"""Object-capture reconstruction settings (ObjectParams: frame sampling, SfM, the small splat
preset, segmentation, meshing and gate thresholds, validated) and its result (ObjectResult)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from services.core.manifest import FrameSamplingParams
from services.reconstruction.align.gates import GateResult
from services.reconstruction.sfm import SfmParams
from services.reconstruction.splat import SplatTrainParams


def object_splat_preset(**overrides: Any) -> SplatTrainParams:
    """The small splat budget of an object capture: 1200 iterations at the scale of 320 px
    frames, up to 40k Gaussians, SH degree 2 (an object fills a third of the frame; the table
    is only there to be cut away; ObjectParams.train_crop_radius crops the views to it).
    Measured on banana seed 101 (2 cores): the rasteriser's blend forward + backward is ~85 %
    of a step (at 39k Gaussians on 320x240 full frames 0.49 s a step, SSIM 0.03, projection
    0.05, Adam + density 0.02; 240 px 0.34 s). Fewer iterations lost the acceptance: 600 with
    at most 20k Gaussians on full frames volume 0.90x, IoU 0.883; 800 on crops IoU 0.853 in
    a bench run (800 on full frames kept it once, IoU 0.913, volume 0.902x: no margin). 1200
    on crops, bench/objects.py at load 4-6: 0.20 s a step, splat 245 s, IoU 0.902."""
    base = {
        "iterations": 1200,
        "max_width": 320,
        "max_gaussians": 40_000,
        "sh_degree": 2,
        "sh_degree_interval": 300,
        "densify_from": 150,
        "densify_until": 900,
        "eval_every": 400,
    }
    return SplatTrainParams(**{**base, **overrides})


@dataclass(frozen=True)
class SegmentationParams:
    """How the object is cut from the support; lengths are fractions of the median camera
    distance to the orbit centre (SfM units are arbitrary, this is the capture's own scale).

    min_opacity: Gaussians fainter than this take no part in the plane fit and clustering.
    zone_radius: only Gaussians this far from the orbit centre are considered (the object is
        what the user walked around).
    plane_threshold: RANSAC inlier distance of the support plane.
    seed_height / grow_height: a Gaussian seeds the object cluster when at least seed_height
        above the plane, and joins it down to grow_height when within cluster_eps of it.
    cluster_eps: DBSCAN neighbourhood; cluster_min_points: DBSCAN core size.
    min_visible_views: multi-view consistency: a Gaussian unoccluded (its depth within
        depth_tolerance of the rendered depth, plus depth_tolerance_sigmas of its own largest
        standard deviation) in 1..min_visible_views-1 registered views is a floater and
        dropped; one unoccluded in none is inside the object and kept (peach seed 102: with
        the bare 2 % tolerance 1320 of 1672 cluster Gaussians were never unoccluded, the
        check kept 299 on one side and the measured extent was 77 x 51 x 70 mm for 69 x 70 x
        63: the scale and carving box followed; with both rules 1619 kept, 70 x 69 x 64).
    support_flat_height / support_flat_cos: a cluster Gaussian in the lowest
        support_flat_height of the object's height lying flat (its thinnest axis within
        acos(support_flat_cos) of the support normal) is the table or the object's shadow
        and is dropped (fractions; measured on banana: silhouette IoU 0.833 -> 0.864).
    """

    min_opacity: float = 0.3
    zone_radius: float = 0.5
    plane_threshold: float = 0.006
    seed_height: float = 0.02
    grow_height: float = 0.004
    cluster_eps: float = 0.03
    cluster_min_points: int = 5
    min_visible_views: int = 2
    depth_tolerance: float = 0.02
    depth_tolerance_sigmas: float = 2.0
    support_flat_height: float = 0.25
    support_flat_cos: float = 0.8
    ransac_iterations: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("zone_radius", "plane_threshold", "seed_height", "cluster_eps",
                     "depth_tolerance"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"SegmentationParams.{name} must be positive")
        if not 0 <= self.grow_height < self.seed_height:
            raise ValueError("SegmentationParams.grow_height must be in [0, seed_height)")
        if not (0 <= self.support_flat_height <= 1 and 0 < self.support_flat_cos <= 1):
            raise ValueError("support_flat_height must be in [0, 1], support_flat_cos in (0, 1]")
        if not 0 <= self.min_opacity < 1:
            raise ValueError("SegmentationParams.min_opacity must be in [0, 1)")
        if self.depth_tolerance_sigmas < 0:
            raise ValueError("SegmentationParams.depth_tolerance_sigmas must be >= 0")
        if self.cluster_min_points < 1 or self.min_visible_views < 1:
            raise ValueError("cluster_min_points and min_visible_views must be positive")


@dataclass(frozen=True)
class ObjectGates:
    """Gate thresholds: registered fraction of the sampled frames, Gaussians in the object
    cluster, and the largest relative deviation of the measured extent proportions (sorted,
    over the longest) from size_m's. Watertightness of the visual mesh is always required."""

    min_registered_fraction: float = 0.6
    min_object_gaussians: int = 150
    max_extent_ratio_error: float = 0.3

    def __post_init__(self) -> None:
        if not 0 < self.min_registered_fraction <= 1:
            raise ValueError("ObjectGates.min_registered_fraction must be in (0, 1]")
        if self.min_object_gaussians < 1 or not self.max_extent_ratio_error > 0:
            raise ValueError("ObjectGates thresholds must be positive")


MeshMethod = Literal["carve", "poisson"]


@dataclass(frozen=True)
class ObjectParams:
    """Everything reconstruct_object decides: frame sampling, SfM, the splat budget, the cut
    from the support, the mesh (mesh_method "carve": space carving of the object splat on
    a `mesh_resolution`^3 grid closed by marching cubes, watertight by construction;
    "poisson": Poisson on the Gaussian centres at octree `mesh_depth`, measured on banana:
    not watertight, Chamfer 1.7 %, volume 1.18; both decimated to `mesh_max_faces` while
    they stay watertight), collision (CoACD via services.assets.convex) and the gates.
    seed_points: up to this many extra splat seeds from the photo-consistent hull above the
    support (objects.seed: SfM leaves a weakly textured object almost without points, 0 =
    off); seed_max_std: their colour consistency bound across views. max_scale_fraction:
    the object splat's Gaussians are capped at this fraction of its longest extent (0 =
    off; measured on banana seed 101: silhouette IoU 0.890 -> 0.905; on the saved splats of
    banana 101 / peach 102 / block 103, IoU at 0: 0.905 / 0.900 / 0.947, 0.03: 0.917 / 0.908 /
    0.871 (the block's uniform faces are a few large Gaussians: capped, they leave holes),
    0.04: 0.910 / 0.907 / 0.908, 0.05: 0.900 / 0.905 / 0.926). cap_rim_only: cap only the
    Gaussians whose principal axes reach outside the carved occupancy at 2 sigma
    (pipeline.reaching_outside; "carve" meshes only): at 0.03 on those splats 0.909 / 0.906 /
    0.937, on a second run of the same captures (its SfM one point off, the splat trained
    from it different) 0.892 / 0.913 / 0.889 where capping all at 0.04 gave 0.893 / 0.912 /
    0.876.
    extent_reach_sigmas / extent_without_support: the measured extents (hence the scale)
    reach this many standard deviations of each Gaussian beyond its centre (a splat's
    surface Gaussians sit inside the surface they draw: peach seed 102's median 1.7 mm
    inside its skin, its extents 5-9 % short on centres), and leave out the support-like
    Gaussians (support_like: the table's texture and shadow grown into the cluster, which
    the object splat drops; on block 203 a skirt 7 % wide on one side). Measured on the six
    held-out captures (banana / peach / block 101-103 and 201-203, re-meshed) with the
    scale against the truth's cameras (metrics.scale_ratio_to_truth): on centres with the
    skirt (session 12's defaults) 1.053 / 1.069 / 0.984 and 1.055 / 1.056 / 0.961, volume
    1.096 / 1.161 / 0.983 and 1.070 / 1.159 / 0.983, peach 202's IoU 0.889; at 1.25 without
    the support 1.032 / 1.044 / 0.973 and 1.027 / 1.030 / 0.954, volume 1.031 / 1.082 /
    0.951 and 0.990 / 1.077 / 0.963, IoU 0.906-0.947, Chamfer 0.48-1.64 %: every bound met on
    all six. At 1.0 peach 202's volume is 1.1003, at 1.5 block 103's IoU 0.896. On captures
    held out from this choice (301-303, trained afresh): scale 1.025 / 1.025 / 0.961 (on
    centres with the skirt 1.032 / 1.052 / 0.986), banana 301 IoU 0.891 either way (0.890),
    peach 302 volume 1.075x (was 1.162x), block 303 IoU 0.884 (was 0.929): the scale is
    nearer the truth on average (mean error over the nine 3.3 % against 4.3 %), the block's
    IoU pays for it once.
    train_crop_radius: the splat trains on each frame cropped to a sphere of this many median
    camera distances around the orbit centre (the object and the support next to it; 0 = full
    frames): on banana seed 101, 0.3 keeps 36 % of the pixels, 1200 iterations 0.46 -> 0.22 s
    a step (load 2-6 / 6-7), the object cluster 530 -> 761 Gaussians, IoU 0.907 -> 0.913.
    sfm: one thread, so the same capture gives the same model and the same splat (on two
    threads SIFT extraction is not reproducible: one point of 1377 differed between two runs
    and the splats trained from them drifted apart, silhouette IoU 0.937 vs 0.889 on block).
    SfM retries with more SIFT features when frames stay unregistered
    (SfmParams.retry_peak_threshold 0.004): block seed 203 registered 53 of 64 frames at
    COLMAP's peak threshold 0.0067 (the 11 last, 100-150 features each, lost; its hull
    bulged where their views should have carved), 64 at 0.004; block 103 at 0.004 for every
    frame: Chamfer 1.30 %, volume 1.000x, peach 102 unchanged, banana 101 worse (SfmParams).
    frames: 64 sampled frames (block seed 103, 480 px, 160-430 SIFT features a frame: 40 split
    SfM into two models, 24 of 40 registered; 64 register all in one model).
    carve_min_free_views / carve_depth_views: carving frees a voxel outside the silhouette
    in that many views / in front of the rendered depth in that many (0 = silhouettes only;
    enclosed voids are filled). Measured on the seed-102 peach / seed-101 banana splats:
    depth in 1 view, silhouette in 1: Chamfer 5.1 % / 0.84 %, volume 0.83 / 0.95;
    silhouettes only in 2: 3.9 % / 0.81 %, 0.98 / 1.05 (the peach splat misses pieces of its
    near surface; the depth there is the far side's and carved the inside away). Depth in
    48 of the 64 views (only what nearly every view sees in front of the surface): the
    block's visual hull keeps a roof over its top face that no silhouette from a 30-degree
    orbit removes; on the saved block 103 splat Chamfer 3.6 % -> 3.1 %, volume 1.03 -> 0.98,
    peach 102 and banana 101 unchanged (8 views: block volume 0.75, 16: 0.84, 32: 0.98).
    carve_width / carve_alpha: the views are rendered this many pixels wide (480: the sampled
        frames' own size) and a pixel is inside the silhouette at this accumulated opacity.
        At 160 px and 0.8 (session 8 to 11) each silhouette pixel was ~2 mm of the object
        and the carved sides came out ~2 mm fat; on the held-out captures (banana 101 /
        peach 102 / block 103, then seeds 201-203, the same splats re-meshed): Chamfer 0.75
        / 3.13 / 4.10 % -> 0.60 / 2.62 / 2.57 % and 0.89 / 3.87 / 2.88 % -> 0.76 / 2.92 /
        2.60 % (all six now within 3 %), volume 1.053 / 1.136 / 0.918 -> 1.095 / 1.161 /
        0.968 and 1.055 / 1.073 / 0.911 -> 1.069 / 1.145 / 0.920 (the peach 14-16 % over
        either way: its scale comes from Gaussian centres ~1.7 mm inside its skin, and the
        unseen skirt under it stays solid). 0.8 at 480 px carves banana and block too thin
        (volume 0.89 / 0.85), 0.65 leaves block 103 at 3.7 %.
    carve_hole_fraction: a hole in a view's silhouette smaller than this fraction of its
        area is a gap in the splat (a translucent patch of a uniform face), not in the
        object: it stays solid (mesh.carve_occupancy). At 0 the block seed 103 splat's gaps,
        seen from neighbouring views, carved a tunnel through it; at 0.02 Chamfer 2.57 ->
        1.31 %, volume 0.968 -> 0.983, IoU 0.919 -> 0.927, banana 101 / peach 102 unchanged.
    Saved into report.json for provenance."""

    frames: FrameSamplingParams = field(
        default_factory=lambda: FrameSamplingParams(frame_count=64, max_side=480)
    )
    sfm: SfmParams = field(default_factory=lambda: SfmParams(retry_peak_threshold=0.004))
    splat: SplatTrainParams = field(default_factory=object_splat_preset)
    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    gates: ObjectGates = field(default_factory=ObjectGates)
    seed_points: int = 4000
    seed_max_std: float = 0.07
    max_scale_fraction: float = 0.03
    train_crop_radius: float = 0.3
    extent_reach_sigmas: float = 1.25
    extent_without_support: bool = True
    cap_rim_only: bool = True
    mesh_method: MeshMethod = "carve"
    mesh_resolution: int = 96
    carve_min_free_views: int = 2
    carve_depth_views: int = 48
    carve_width: int = 480
    carve_alpha: float = 0.5
    carve_hole_fraction: float = 0.02
    mesh_depth: int = 7
    mesh_max_faces: int = 2000
    collision_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if self.mesh_method not in ("carve", "poisson"):
            raise ValueError("ObjectParams.mesh_method must be 'carve' or 'poisson'")
        if not 16 <= self.mesh_resolution <= 256:
            raise ValueError("ObjectParams.mesh_resolution must be in [16, 256]")
        if self.carve_min_free_views < 1 or self.carve_depth_views < 0:
            raise ValueError("carve_min_free_views must be >= 1 and carve_depth_views >= 0")
        if not 32 <= self.carve_width <= 1600 or not 0 < self.carve_alpha < 1:
            raise ValueError("carve_width must be in [32, 1600] and carve_alpha in (0, 1)")
        if not 0 <= self.carve_hole_fraction < 1:
            raise ValueError("ObjectParams.carve_hole_fraction must be in [0, 1)")
        if not 4 <= self.mesh_depth <= 10:
            raise ValueError("ObjectParams.mesh_depth must be in [4, 10]")
        if not 0 <= self.max_scale_fraction <= 1:
            raise ValueError("ObjectParams.max_scale_fraction must be in [0, 1]")
        if self.extent_reach_sigmas < 0:
            raise ValueError("ObjectParams.extent_reach_sigmas must be >= 0")
        if self.seed_points < 0 or not self.seed_max_std > 0:
            raise ValueError("ObjectParams.seed_points must be >= 0 and seed_max_std positive")
        if self.train_crop_radius < 0:
            raise ValueError("ObjectParams.train_crop_radius must be >= 0 (0: full frames)")
        if self.mesh_max_faces < 100:
            raise ValueError("ObjectParams.mesh_max_faces must be at least 100")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ObjectResult:
    """What reconstruct_object produced. passed only when every gate passed; reason names the
    failed gates and what to film instead. Paths exist once the step that writes them ran
    (splat.ply and visual.obj in the object frame: meters, centred in x/y, resting face down
    on z = 0). extent_m: the measured (x, y, z) extent after scaling; scale: SfM units to
    meters. metrics: ground-truth comparison when one was given."""

    passed: bool
    reason: str
    gates: tuple[GateResult, ...]
    out_dir: Path
    splat_ply: Path | None = None
    visual_mesh: Path | None = None
    collision_meshes: tuple[Path, ...] = ()
    extent_m: tuple[float, float, float] | None = None
    scale: float | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def report_path(self) -> Path:
        return self.out_dir / "report.json"
