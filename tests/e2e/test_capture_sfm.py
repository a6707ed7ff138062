"""Synthetic captures are reconstructable: for both examples, the video goes through the real
ingest frame sampler and pycolmap (SIFT, sequential matching, incremental mapping with the
ground-truth pinhole intrinsics); nearly every frame registers, the registered camera
centres match the ground truth after a similarity transform, and a textured robot yields
SfM points on its surface."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from services.core.camera import pose_to_matrix  # noqa: E402
from services.core.manifest import FrameSamplingParams  # noqa: E402
from services.reconstruction.frames import sample_frames  # noqa: E402
from services.synthetic.capture import synthesize_capture  # noqa: E402
from services.synthetic.world import posed_robot_mesh  # noqa: E402

pytestmark = pytest.mark.e2e

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
FRAMES = 40
SIZE = (480, 360)
# SfM points within this distance of the posed robot surface count as points on the robot.
ROBOT_POINT_TOLERANCE_M = 0.01


def similarity_umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R (3x3) and translation t minimising |s R src + t - dst| over (N, 3)
    point pairs (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    u, sigma, vt = np.linalg.svd(xd.T @ xs / len(src))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt))
    rot = u @ d @ vt
    scale = float(np.trace(np.diag(sigma) @ d) / xs.var(0).sum())
    return scale, rot, mu_d - scale * rot @ mu_s


def reconstruct(capture: Path, work: Path) -> dict:
    """Ingest-sample the capture, run pycolmap with the ground-truth intrinsics, align the
    registered camera centres to the ground truth; return the metrics."""
    truth = json.loads((capture / "ground_truth.json").read_text())
    images = work / "images"
    report = sample_frames(
        capture / "capture.mp4", images, FrameSamplingParams(frame_count=FRAMES, blur_ratio=0.0)
    )
    source_index = {f.file: f.source_frame_index for f in report.frames}
    k = truth["frames"][0]["intrinsics"]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # Ground truth uses OpenCV pixel centres; COLMAP puts the first pixel's centre at 0.5.
    reader.camera_params = f"{k['fx']},{k['fy']},{k['cx'] + 0.5},{k['cy'] + 0.5}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    extraction.use_gpu = False
    database = work / "database.db"
    started = time.perf_counter()
    pycolmap.extract_features(
        database,
        images,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 8
    pairing.num_threads = 2
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    matching.use_gpu = False
    pycolmap.match_sequential(
        database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
    )
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.ba_refine_focal_length = False
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    mapping.num_threads = 2
    mapping.random_seed = 0
    models = pycolmap.incremental_mapping(database, images, work / "sparse", options=mapping)
    sfm_s = time.perf_counter() - started
    assert models, "pycolmap built no model"
    model = max(models.values(), key=lambda r: r.num_reg_images())

    sfm_centres, true_centres = [], []
    for image in model.images.values():
        if image.has_pose:
            sfm_centres.append(image.projection_center())
            pose = np.array(truth["frames"][source_index[image.name]]["robot_base_from_camera"])
            true_centres.append(pose[:3, 3])
    sfm_centres, true_centres = np.array(sfm_centres), np.array(true_centres)
    scale, rot, shift = similarity_umeyama(sfm_centres, true_centres)
    errors = np.linalg.norm((scale * (rot @ sfm_centres.T)).T + shift - true_centres, axis=1)

    points = np.array([p.xyz for p in model.points3D.values()])
    points_base = (scale * (rot @ points.T)).T + shift
    return {
        "sampled_frames": len(report.frames),
        "registered": model.num_reg_images(),
        "models": len(models),
        "points": len(points),
        "mean_reprojection_px": float(model.compute_mean_reprojection_error()),
        "centre_error_mean_mm": float(1000 * errors.mean()),
        "centre_error_max_mm": float(1000 * errors.max()),
        "sfm_s": sfm_s,
        "points_base": points_base,
    }


def robot_surface_distances(truth: dict, manifest: dict, points_base: np.ndarray) -> np.ndarray:
    """Distance (meters) from each point (robot base frame) to the posed robot's surface,
    approximated by a dense surface sample."""
    import trimesh
    from scipy.spatial import cKDTree

    from services.robots import get_robot

    mesh = posed_robot_mesh(
        get_robot(truth["robot"]),
        truth["capture_joint_positions"],
        pose_to_matrix(_pose(manifest["robot"].get("base_pose"))),
    )
    surface, _ = trimesh.sample.sample_surface(mesh, 300_000, seed=0)
    return cKDTree(surface).query(points_base)[0]


def _pose(data: dict | None):
    from services.core.manifest import Pose

    return Pose(position=(0.0, 0.0, 0.0)) if data is None else Pose.model_validate(data)


@pytest.mark.parametrize(
    ("example", "textured"),
    [
        ("block_into_bowl", True),
        ("fruit_packing", True),
        ("block_into_bowl", False),
        ("fruit_packing", False),
    ],
)
def test_capture_reconstructs_and_aligns_to_ground_truth(example, textured, tmp_path: Path):
    capture = tmp_path / "capture"
    result = synthesize_capture(
        EXAMPLES / example / "manifest.json",
        capture,
        seed=11,
        frames=FRAMES,
        size=SIZE,
        textured_robot=textured,
    )
    metrics = reconstruct(capture, tmp_path / "sfm")
    truth = json.loads((capture / "ground_truth.json").read_text())
    manifest = json.loads((capture / "manifest.json").read_text())
    distances = robot_surface_distances(truth, manifest, metrics.pop("points_base"))
    on_robot = distances < ROBOT_POINT_TOLERANCE_M
    metrics.update(
        robot=truth["robot"],
        textured_robot=textured,
        capture_s=round(result.total_s, 2),
        render_ms_per_image=round(result.render_ms_per_image, 1),
        robot_points=int(on_robot.sum()),
        robot_point_median_mm=float(1000 * np.median(distances[on_robot]))
        if on_robot.any()
        else None,
    )
    print(f"\n{example} textured={textured}: {json.dumps(metrics, default=float)}")

    assert metrics["registered"] >= 0.9 * metrics["sampled_frames"], metrics
    assert metrics["sampled_frames"] >= 0.9 * FRAMES
    assert metrics["centre_error_mean_mm"] < 10.0, metrics
    assert metrics["centre_error_max_mm"] < 30.0, metrics
    if textured:
        assert metrics["robot_points"] >= 100, metrics
