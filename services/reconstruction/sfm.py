"""Structure from motion with pycolmap on the ingested frames: SIFT extraction, sequential
matching, incremental (or global) mapping, with the capture camera's intrinsics fixed when
known. Returns an SfmResult whose report says how well it went; infeasible is data."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image

from services.core.errors import InvalidInput
from services.core.manifest import Intrinsics
from services.reconstruction.rolling_shutter import (
    RollingShutterFit,
    RollingShutterParams,
    observations_from_model,
    refine,
)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SfmStatus = Literal["ok", "too_few_frames", "no_model", "too_few_registered"]


def require_pycolmap():
    """The pycolmap module, or an install hint when this install lacks it."""
    try:
        import pycolmap
    except ModuleNotFoundError as e:  # the API-only install has no reconstruction extras
        raise ModuleNotFoundError(
            "structure from motion needs pycolmap: pip install 'pycolmap==4.2.1'"
        ) from e
    return pycolmap


@dataclass(frozen=True)
class SfmParams:
    """How run_sfm reconstructs.

    mapper: "incremental" (COLMAP) or "global" (GLOMAP-style, in pycolmap). Measured on
        48 frames at 640x480 (bench/align.py): incremental maps in 3.6-4.0 s, global in 5.8-7.1 s,
        both registering every frame, so incremental stays the default.
    sequential_overlap: each frame is matched with this many following frames.
    loop_detection: also match by vocabulary-tree retrieval (needs a vocabulary tree file).
    max_image_size: frames are downscaled to this longest side (pixels) for extraction.
    max_num_features: SIFT features kept per frame.
    sift_peak_threshold: SIFT's difference-of-Gaussians peak threshold (None: COLMAP's
        0.0067); lower finds more features in weak texture. Measured on block seed 203's
        64-frame object orbit (480 px, 100-400 features a frame): 53 of 64 frames registered
        at the default (the 11 last, 100-150 features each, lost), 64 at 0.004 (1,889 points
        against 953, extraction 6.2 -> 6.8 s); exhaustive matching instead registered 54.
    retry_peak_threshold: when frames stay unregistered (or no model is built), run SfM
        again with SIFT at this peak threshold and keep the result with more registered
        frames (None: no retry); the report's `retry` says what happened. Not a lower
        threshold for every capture: on a well-textured one it changes the model for no
        gain (object orbit banana seed 101, 64 of 64 frames either way: its carved mesh's
        volume 1.095x -> 1.131x, silhouette IoU 0.902 -> 0.885).
    camera_model: COLMAP model estimated when no intrinsics are given.
    refine_intrinsics: also refine given intrinsics in bundle adjustment (default: fixed).
    min_registered_images: fewer registered frames than this is infeasible.
    num_threads: CPU threads for extraction (and matching and mapping unless deterministic).
    deterministic: match and map on one thread. Measured with pycolmap 4.2.1: with two
        matching threads the surviving matches change from run to run (a few points and
        millimetres of camera drift); single-threaded, the same frames give the same points
        and poses within about 1e-4 model units (0.03 mm here). Extraction is not quite
        reproducible on two threads: 64 frames of block seed 103's object capture gave 1374
        and 1377 points in two runs, 1377 and 1377 with num_threads=1 (22.8 s against 16.3 s
        at load 4), so every stage uses one thread by default: the same capture gives the same
        model, splat and alignment (on two threads bench/fidelity.py's panda / textured /
        shadows_specular case gave a no-stills scale error of 0.29 % in one run and 0.32 %
        in the next, either side of the issue's 0.3 % bound). Matching and mapping are about
        a third of the time.
    seed: the mapper's random seed.
    max_trajectory_jump: a registered frame whose camera centre or view direction is more
        than this many typical deviations off the trajectory through its neighbours is
        mis-registered and dropped from the model (0: keep every frame). A hand-held video
        moves smoothly; SfM that matched a repetitive texture (brick, tiles) to the wrong
        place puts a frame metres away while its reprojection error stays low. The typical
        deviation is the median over the frames (at least 2 % of the median step between
        frames and 0.05 degrees), so the test is scale-free.
    trajectory_neighbours: registered frames on each side the trajectory is fitted through.
    rolling_shutter: refine the model for a rolling shutter (rolling_shutter.py) when the
        frames' times are given: each observation seen from where the camera was at its
        row's readout time, the readout estimated (or rolling_shutter_readout_s when known).
        Measured on fidelity run 3's xArm7 capture with a 30 ms readout: cameras 4.6 mm /
        0.245 deg off the best similarity -> 1.7 mm / 0.081 deg (readout estimated 27.9 ms),
        11 s on 48 frames; a global-shutter capture estimates 2 ms and is left as it was.
    """

    mapper: Literal["incremental", "global"] = "incremental"
    sequential_overlap: int = 8
    loop_detection: bool = False
    max_image_size: int = 1600
    max_num_features: int = 8192
    sift_peak_threshold: float | None = None
    retry_peak_threshold: float | None = None
    camera_model: str = "SIMPLE_RADIAL"
    refine_intrinsics: bool = False
    min_registered_images: int = 3
    num_threads: int = 1
    deterministic: bool = True
    seed: int = 0
    max_trajectory_jump: float = 10.0
    trajectory_neighbours: int = 3
    rolling_shutter: bool = True
    rolling_shutter_readout_s: float | None = None

    def __post_init__(self) -> None:
        if self.mapper not in ("incremental", "global"):
            raise ValueError(f"mapper must be 'incremental' or 'global', got {self.mapper!r}")
        if not 1 <= self.sequential_overlap <= 200:
            raise ValueError("sequential_overlap must be between 1 and 200")
        if not 64 <= self.max_image_size <= 8192:
            raise ValueError("max_image_size must be between 64 and 8192")
        if not 64 <= self.max_num_features <= 65536:
            raise ValueError("max_num_features must be between 64 and 65536")
        for name in ("sift_peak_threshold", "retry_peak_threshold"):
            value = getattr(self, name)
            if value is not None and not 0 < value < 0.1:
                raise ValueError(f"{name} must be in (0, 0.1) or None")
        if self.min_registered_images < 2:
            raise ValueError("min_registered_images must be at least 2")
        if self.num_threads < 1:
            raise ValueError("num_threads must be positive")
        if not 0 <= self.seed < 2**31:
            raise ValueError("seed must be in [0, 2**31)")
        if self.max_trajectory_jump < 0:
            raise ValueError("max_trajectory_jump must be >= 0 (0: no check)")
        if not 2 <= self.trajectory_neighbours <= 20:
            raise ValueError("trajectory_neighbours must be between 2 and 20")
        if self.rolling_shutter_readout_s is not None:
            RollingShutterParams(readout_s=self.rolling_shutter_readout_s)


@dataclass(frozen=True)
class SfmReport:
    """What the reconstruction achieved. Fractions in [0, 1]; reprojection error in pixels;
    track length in observations per 3-D point; timings in seconds; `camera` holds the
    capture camera's pinhole intrinsics in the OpenCV convention (pixel centres at integer
    coordinates) as used (given) or estimated, or None without a model. `registered`
    counts the frames kept; `misregistered_frames` the ones SfM registered off the
    trajectory, dropped from the model (`misregistered` of them)."""

    frames: int
    registered: int
    registered_fraction: float
    models: int
    points: int
    observations: int
    mean_reprojection_error_px: float | None
    mean_track_length: float | None
    camera: dict[str, Any] | None
    timings_s: dict[str, float]
    params: dict[str, Any]
    misregistered: int = 0
    misregistered_frames: list[str] = field(default_factory=list)
    # RollingShutterFit.to_dict() when the refinement ran, else None (no frame times or off).
    rolling_shutter: dict[str, Any] | None = None
    # SfmParams.retry_peak_threshold's retry when it ran: peak_threshold, registered_first,
    # registered_retry, kept ("first" / "retry"); else None.
    retry: dict[str, Any] | None = None

    @property
    def sift_peak_threshold(self) -> float | None:
        """The SIFT peak threshold the model's features were extracted with (None: COLMAP's):
        other images matched against the model (the deployment stills) are extracted alike."""
        return (self.params or {}).get("sift_peak_threshold")

    @property
    def misregistered_fraction(self) -> float:
        """Dropped frames over the frames SfM registered (kept + dropped)."""
        total = self.registered + self.misregistered
        return self.misregistered / total if total else 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SfmResult:
    """run_sfm's outcome: success with `model_path` (a COLMAP sparse model folder), or
    status/reason saying why not. `database_path` holds the features and matches either
    way (anchoring matches deployment stills against it)."""

    success: bool
    status: SfmStatus
    reason: str
    report: SfmReport
    out_dir: Path
    database_path: Path
    model_path: Path | None = None
    image_dir: Path | None = None
    image_names: tuple[str, ...] = field(default_factory=tuple)

    def load_model(self):
        """The pycolmap.Reconstruction at model_path (raises when there is none)."""
        if self.model_path is None:
            raise ValueError(f"SfM produced no model: {self.reason}")
        return require_pycolmap().Reconstruction(str(self.model_path))

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "report": self.report.to_dict(),
            "out_dir": str(self.out_dir),
            "database_path": str(self.database_path),
            "model_path": None if self.model_path is None else str(self.model_path),
            "image_dir": None if self.image_dir is None else str(self.image_dir),
            "image_names": list(self.image_names),
        }


def colmap_pinhole_params(intrinsics: Intrinsics, width: int, height: int) -> list[float]:
    """COLMAP camera parameters (PINHOLE fx, fy, cx, cy, or OPENCV / FULL_OPENCV with the
    distortion) for frames of width x height pixels, from manifest intrinsics given in the
    OpenCV convention for intrinsics.width x intrinsics.height frames.

    The frames may have been downscaled at ingest: a pixel position scales as
    u' + 0.5 = (u + 0.5) * s in the continuous convention COLMAP uses, where the first
    pixel's centre is at 0.5, so cx_colmap = (cx + 0.5) * s."""
    sx, sy = width / intrinsics.width, height / intrinsics.height
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise InvalidInput(
            f"frames are {width}x{height} but the intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}: the aspect ratio differs",
            errors=[{"path": "intrinsics", "message": "aspect ratio differs from the frames"}],
        )
    params = [
        intrinsics.fx * sx,
        intrinsics.fy * sy,
        (intrinsics.cx + 0.5) * sx,
        (intrinsics.cy + 0.5) * sy,
    ]
    return params + list(intrinsics.distortion)


def _camera_model_for(intrinsics: Intrinsics) -> tuple[str, int]:
    """(COLMAP model name, number of distortion parameters it takes)."""
    n = len(intrinsics.distortion)
    if n == 0:
        return "PINHOLE", 0
    if n == 4:
        return "OPENCV", 4
    if n <= 8:
        return "FULL_OPENCV", 8
    raise InvalidInput("distortion takes at most 8 coefficients")


def camera_to_intrinsics(camera) -> dict[str, Any]:
    """A pycolmap camera as OpenCV-convention intrinsics (fx, fy, cx, cy in pixels with
    pixel centres at integer coordinates, plus the model's extra parameters)."""
    fx, fy = float(camera.focal_length_x), float(camera.focal_length_y)
    return {
        "model": camera.model_name if hasattr(camera, "model_name") else str(camera.model),
        "width": int(camera.width),
        "height": int(camera.height),
        "fx": fx,
        "fy": fy,
        "cx": float(camera.principal_point_x) - 0.5,
        "cy": float(camera.principal_point_y) - 0.5,
        "params": [float(v) for v in camera.params],
    }


def list_frames(frames_dir: Path) -> list[str]:
    """Image files directly in frames_dir, sorted by name (ingest names them in time order)."""
    return sorted(
        p.name for p in frames_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
    )


def run_sfm(
    frames_dir: str | Path,
    out_dir: str | Path,
    *,
    intrinsics: Intrinsics | None = None,
    params: SfmParams | None = None,
    frame_times: Mapping[str, float] | None = None,
) -> SfmResult:
    """Reconstruct the frames in frames_dir (image files, sorted by name = time order) into
    out_dir: database.db, sparse/<k>/ (COLMAP models; the largest is the result) and
    sfm_report.json. `intrinsics` (OpenCV convention, pixels, for the capture video) are used
    for every frame, rescaled to the frames' size, and kept fixed unless
    params.refine_intrinsics; without them the camera is estimated (params.camera_model).
    frame_times (frame file -> seconds into the video, see frames.frame_times) enable the
    rolling-shutter refinement (SfmParams.rolling_shutter).

    Returns a result with success False (status too_few_frames / no_model /
    too_few_registered) when the frames cannot be reconstructed. Raises InvalidInput only on
    misuse: no such folder, or intrinsics that do not fit the frames. With
    params.retry_peak_threshold, frames left unregistered send SfM over the frames again with
    more SIFT features (in out_dir/retry) and the result with more registered frames is the
    one left in out_dir."""
    params = params or SfmParams()
    frames_dir, out_dir = Path(frames_dir), Path(out_dir)
    first = _run_sfm_once(frames_dir, out_dir, intrinsics, params, frame_times)
    registered = first.report.registered if first.success else 0
    if params.retry_peak_threshold is None or registered >= first.report.frames:
        return first
    retry_dir = out_dir / "retry"
    shutil.rmtree(retry_dir, ignore_errors=True)
    more_features = dataclasses.replace(
        params, sift_peak_threshold=params.retry_peak_threshold, retry_peak_threshold=None
    )
    retry = _run_sfm_once(frames_dir, retry_dir, intrinsics, more_features, frame_times)
    more = retry.report.registered if retry.success else 0
    kept = "retry" if more > registered else "first"
    log.info("SfM: %d of %d frames registered, %d with more features: kept the %s",
             registered, first.report.frames, more, kept)  # fmt: skip
    info = {
        "peak_threshold": params.retry_peak_threshold,
        "registered_first": registered,
        "registered_retry": more,
        "kept": kept,
    }
    if kept == "retry":
        for name in ("database.db", "sparse"):
            target = out_dir / name
            if target.is_dir():
                shutil.rmtree(target)
            else:
                target.unlink(missing_ok=True)
            (retry_dir / name).rename(target)
        model = None if retry.model_path is None else out_dir / "sparse" / retry.model_path.name
        first = dataclasses.replace(
            retry, out_dir=out_dir, database_path=out_dir / "database.db", model_path=model
        )
    shutil.rmtree(retry_dir, ignore_errors=True)
    result = dataclasses.replace(first, report=dataclasses.replace(first.report, retry=info))
    _write_report(out_dir, result)
    return result


def _run_sfm_once(
    frames_dir: Path,
    out_dir: Path,
    intrinsics: Intrinsics | None,
    params: SfmParams,
    frame_times: Mapping[str, float] | None,
) -> SfmResult:
    """One pass of run_sfm (extraction, matching, mapping, checks) into out_dir."""
    pycolmap = require_pycolmap()
    if not frames_dir.is_dir():
        raise InvalidInput(f"no frames folder at {frames_dir}")
    names = list_frames(frames_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    database = out_dir / "database.db"
    sparse = out_dir / "sparse"
    # A rerun overwrites: COLMAP would otherwise append features to the old database.
    database.unlink(missing_ok=True)
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()
    timings: dict[str, float] = {}
    started = time.perf_counter()

    def fail(status: SfmStatus, reason: str, **report: Any) -> SfmResult:
        timings["total_s"] = time.perf_counter() - started
        result = SfmResult(
            success=False,
            status=status,
            reason=reason,
            report=_report(names, params, timings, **report),
            out_dir=out_dir,
            database_path=database,
            image_dir=frames_dir,
            image_names=tuple(names),
        )
        _write_report(out_dir, result)
        return result

    if len(names) < params.min_registered_images:
        return fail(
            "too_few_frames",
            f"only {len(names)} frame(s) to reconstruct from; need at least "
            f"{params.min_registered_images} (the capture is too short or too blurry)",
        )

    reader = _reader_options(pycolmap, frames_dir / names[0], intrinsics, params)
    _extract_and_match(pycolmap, database, frames_dir, names, reader, params, timings)

    t0 = time.perf_counter()
    models = _map(pycolmap, database, frames_dir, sparse, params, intrinsics is not None)
    timings["map_s"] = time.perf_counter() - t0
    if not models:
        return fail(
            "no_model",
            "SfM could not initialise a model: the frames share too few matched features "
            "(featureless, blurry, or too little overlap between neighbouring frames)",
        )
    model_path, best = _largest_model(models, sparse)
    dropped = drop_misregistered_frames(best, names, params)
    if dropped:
        log.info("SfM: dropped %d mis-registered frame(s): %s", len(dropped), ", ".join(dropped))
    shutter = None
    if frame_times and params.rolling_shutter:
        t0 = time.perf_counter()
        fit = refine_for_rolling_shutter(
            best, frame_times, RollingShutterParams(readout_s=params.rolling_shutter_readout_s)
        )
        timings["rolling_shutter_s"] = time.perf_counter() - t0
        shutter = fit.to_dict()
        if fit.applied:
            log.info("SfM: rolling shutter %.1f ms, model refined", 1000.0 * fit.readout_s)
    if dropped or (shutter or {}).get("applied"):
        best.write(str(model_path))  # once, with every change to SfM's model
    registered = best.num_reg_images()
    stats = _model_stats(best, len(models)) | {
        "misregistered_frames": dropped,
        "rolling_shutter": shutter,
    }
    if registered < params.min_registered_images:
        return fail(
            "too_few_registered",
            f"only {registered} of {len(names)} frames registered; need at least "
            f"{params.min_registered_images}",
            **stats,
        )
    timings["total_s"] = time.perf_counter() - started
    off = f" ({len(dropped)} more dropped as mis-registered)" if dropped else ""
    result = SfmResult(
        success=True,
        status="ok",
        reason=f"{registered} of {len(names)} frames registered{off}",
        report=_report(names, params, timings, **stats),
        out_dir=out_dir,
        database_path=database,
        model_path=model_path,
        image_dir=frames_dir,
        image_names=tuple(names),
    )
    _write_report(out_dir, result)
    return result


def refine_for_rolling_shutter(
    model, frame_times: Mapping[str, float], params: RollingShutterParams
) -> RollingShutterFit:
    """rolling_shutter.refine on a pycolmap Reconstruction, in place: the refined poses and
    points replace SfM's when the fit is applied. frame_times: image name -> seconds into the
    video; images without one keep their pose and take no part."""
    pycolmap = require_pycolmap()
    obs, image_ids, point_ids = observations_from_model(model, frame_times)
    refined, fit = refine(obs, params)
    if not fit.applied:
        return fit
    for a, image_id in enumerate(image_ids):
        rotation = refined.rotations[a]
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ refined.centers[a])
        model.images[image_id].frame.rig_from_world = pose
    for b, point_id in enumerate(point_ids):
        model.points3D[point_id].xyz = refined.points[b]
    return fit


def load_sfm_result(sfm_dir: str | Path, frames_dir: str | Path) -> SfmResult:
    """run_sfm's result rebuilt from its files (sfm_report.json, database.db, sparse/) in
    sfm_dir, e.g. another worker's scratch directory downloaded here; frames_dir holds the
    frames it was built from."""
    sfm_dir = Path(sfm_dir)
    data = json.loads((sfm_dir / "sfm_report.json").read_text())
    models = sorted((sfm_dir / "sparse").iterdir()) if (sfm_dir / "sparse").is_dir() else []
    model = Path(data["model_path"]).name if data.get("model_path") else None
    return SfmResult(
        success=data["success"],
        status=data["status"],
        reason=data["reason"],
        report=SfmReport(**data["report"]),
        out_dir=sfm_dir,
        database_path=sfm_dir / "database.db",
        model_path=(sfm_dir / "sparse" / model) if model else (models[0] if models else None),
        image_dir=Path(frames_dir),
        image_names=tuple(data.get("image_names", ())),
    )


def _reader_options(pycolmap, first_frame: Path, intrinsics: Intrinsics | None, params: SfmParams):
    """How COLMAP reads the frames: the capture intrinsics (rescaled to the frames' size) as
    one fixed camera when declared, else params.camera_model to be estimated."""
    reader = pycolmap.ImageReaderOptions()
    if intrinsics is not None:
        with Image.open(first_frame) as first:
            width, height = first.size
        model, _ = _camera_model_for(intrinsics)
        reader.camera_model = model
        values = colmap_pinhole_params(intrinsics, width, height)
        if model == "FULL_OPENCV":
            values += [0.0] * (12 - len(values))
        reader.camera_params = ",".join(repr(float(v)) for v in values)
    else:
        reader.camera_model = params.camera_model
    return reader


def _extract_and_match(
    pycolmap,
    database: Path,
    frames_dir: Path,
    names: list[str],
    reader,
    params: SfmParams,
    timings: dict[str, float],
) -> None:
    """SIFT features of every frame (CPU) and sequential matching into the database."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = params.num_threads
    extraction.use_gpu = False
    extraction.max_image_size = params.max_image_size
    extraction.sift.max_num_features = params.max_num_features
    if params.sift_peak_threshold is not None:
        extraction.sift.peak_threshold = params.sift_peak_threshold
    t0 = time.perf_counter()
    pycolmap.extract_features(
        database,
        frames_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    timings["extract_s"] = time.perf_counter() - t0

    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = params.sequential_overlap
    pairing.loop_detection = params.loop_detection
    serial_threads = 1 if params.deterministic else params.num_threads
    pairing.num_threads = serial_threads
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = serial_threads
    matching.use_gpu = False
    t0 = time.perf_counter()
    pycolmap.match_sequential(
        database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
    )
    timings["match_s"] = time.perf_counter() - t0


def _largest_model(models: dict, sparse: Path) -> tuple[Path, Any]:
    """(its folder, the model) of the model with most registered images (the lowest index
    among equals), written out when the mapper did not."""
    best_key, best = max(models.items(), key=lambda kv: (kv[1].num_reg_images(), -kv[0]))
    model_path = sparse / str(best_key)
    if not (model_path / "cameras.bin").exists():  # the global mapper may not write them
        model_path.mkdir(parents=True, exist_ok=True)
        best.write(str(model_path))
    return model_path, best


def _map(pycolmap, database: Path, images: Path, sparse: Path, params: SfmParams, fixed: bool):
    """{index: Reconstruction} from the chosen mapper (empty when nothing initialised)."""
    refine = params.refine_intrinsics or not fixed
    threads = 1 if params.deterministic else params.num_threads
    if params.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = threads
        options.random_seed = params.seed
        options.mapper.num_threads = threads
        options.mapper.random_seed = params.seed
        ba = options.mapper.bundle_adjustment
        ba.refine_focal_length = refine
        ba.refine_principal_point = False
        ba.refine_extra_params = refine
        # No CUDA in the CPU workers; pycolmap would otherwise probe for a GPU solver.
        ba.ceres.use_gpu = False
        options.mapper.global_positioning.use_gpu = False
        return pycolmap.global_mapping(database, images, sparse, options=options)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = refine
    # A phone's principal point is poorly observable; COLMAP keeps it fixed by default too.
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = refine
    options.num_threads = threads
    options.random_seed = params.seed
    return pycolmap.incremental_mapping(database, images, sparse, options=options)


# The first and last frames are extrapolated to from one side: their deviations run larger.
EDGE_TOLERANCE = 4.0


@dataclass(frozen=True)
class TrajectoryCheck:
    """trajectory_jumps' verdict per frame: position and view-direction deviation from the
    trajectory through its neighbours (model units, degrees), each over its typical value
    (`jump`: the larger), and whether the frame is mis-registered."""

    position_deviation: np.ndarray
    angle_deviation_deg: np.ndarray
    jump: np.ndarray
    misregistered: np.ndarray


def trajectory_jumps(
    times: np.ndarray,
    centres: np.ndarray,
    view_dirs: np.ndarray,
    *,
    neighbours: int = 3,
    max_jump: float = 10.0,
) -> TrajectoryCheck:
    """Which frames of a smooth camera path were registered off it. times (N,): when each
    frame was taken (any unit, increasing: a frame's index in the video); centres (N, 3):
    camera centres (any frame and scale); view_dirs (N, 3): optical axes (unit).

    Each frame's centre and axis are predicted by least-squares polynomials in time through
    up to `neighbours` kept frames on each side, without the frame itself (see _deviations);
    a frame with neighbours on one side only (the first and last) is extrapolated to and
    allowed EDGE_TOLERANCE times the deviation. The worst frame whose deviation exceeds
    `max_jump` typical deviations is marked and left out of every later fit, until none is
    left, so two adjacent bad frames do not hide each other. Fewer than 5 frames: nothing is
    marked."""
    times = np.asarray(times, dtype=np.float64)
    centres = np.asarray(centres, dtype=np.float64)
    dirs = np.asarray(view_dirs, dtype=np.float64)
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    n = len(times)
    bad = np.zeros(n, dtype=bool)
    if n < 5 or max_jump <= 0:
        zeros = np.zeros(n)
        return TrajectoryCheck(zeros, zeros, zeros, bad)
    while True:
        keep = np.flatnonzero(~bad)
        pos_dev, ang_dev, one_sided = _deviations(times, centres, dirs, keep, neighbours)
        steps = np.linalg.norm(np.diff(centres[keep], axis=0), axis=1)
        inner = keep[~one_sided[keep]]
        inner = inner if len(inner) else keep
        pos_scale = max(float(np.median(pos_dev[inner])), 0.02 * float(np.median(steps)), 1e-12)
        ang_scale = max(float(np.median(ang_dev[inner])), 0.05)
        jump = np.maximum(pos_dev / pos_scale, ang_dev / ang_scale)
        jump = np.where(one_sided, jump / EDGE_TOLERANCE, jump)
        candidates = np.where(bad, -np.inf, jump)
        worst = int(np.argmax(candidates))
        if candidates[worst] <= max_jump or len(keep) <= 5:
            return TrajectoryCheck(pos_dev, ang_dev, jump, bad)
        bad[worst] = True


def _deviations(
    times: np.ndarray, centres: np.ndarray, dirs: np.ndarray, keep: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame's distance and angle (degrees) from the prediction of its kept neighbours,
    and whether those neighbours lie on one side of it only.

    The prediction that fits best among three counts: a quadratic through both sides, a line
    through the earlier side, a line through the later side. A good frame beside a bad one
    is then judged by its clean side, while a bad frame stays far from all three."""
    n = len(times)
    pos_dev, ang_dev = np.full(n, np.inf), np.full(n, np.inf)
    one_sided = np.zeros(n, dtype=bool)
    for i in range(n):
        before = keep[keep < i][-k:]
        after = keep[keep > i][:k]
        one_sided[i] = not (len(before) and len(after))
        fits = [(before, 1), (after, 1)]
        if not one_sided[i] and len(before) + len(after) >= 4:
            fits.append((np.concatenate([before, after]), 2))
        for near, degree in fits:
            if len(near) < 2:
                continue
            basis = np.vander(times[near] - times[i], degree + 1)
            # The prediction at the frame's own time is the constant term of the fit.
            centre = np.linalg.lstsq(basis, centres[near], rcond=None)[0][-1]
            axis = np.linalg.lstsq(basis, dirs[near], rcond=None)[0][-1]
            axis = axis / max(float(np.linalg.norm(axis)), 1e-12)
            cos = float(np.clip(dirs[i] @ axis, -1.0, 1.0))
            pos_dev[i] = min(pos_dev[i], float(np.linalg.norm(centres[i] - centre)))
            ang_dev[i] = min(ang_dev[i], float(np.degrees(np.arccos(cos))))
    pos_dev[~np.isfinite(pos_dev)] = 0.0
    ang_dev[~np.isfinite(ang_dev)] = 0.0
    return pos_dev, ang_dev, one_sided


def drop_misregistered_frames(model, names: list[str], params: SfmParams) -> list[str]:
    """Deregister from `model` (a pycolmap.Reconstruction) the frames trajectory_jumps marks,
    the time of a frame being its place in `names` (time order); their names, in time order."""
    order = {name: k for k, name in enumerate(names)}
    images = sorted(
        (img for img in model.images.values() if img.has_pose and img.name in order),
        key=lambda img: order[img.name],
    )
    if params.max_trajectory_jump <= 0 or len(images) < 5:
        return []
    centres, dirs = [], []
    for img in images:
        cam_from_world = img.cam_from_world().matrix()
        rotation, translation = cam_from_world[:, :3], cam_from_world[:, 3]
        centres.append(-rotation.T @ translation)
        dirs.append(rotation[2])  # the camera's +z axis in the model frame
    check = trajectory_jumps(
        np.array([order[img.name] for img in images], dtype=np.float64),
        np.array(centres),
        np.array(dirs),
        neighbours=params.trajectory_neighbours,
        max_jump=params.max_trajectory_jump,
    )
    dropped = []
    for img, bad in zip(images, check.misregistered, strict=True):
        if bad:
            model.deregister_frame(img.frame_id)
            dropped.append(img.name)
    return dropped


def _model_stats(model, n_models: int) -> dict[str, Any]:
    camera = next(iter(model.cameras.values()), None)
    n_points = int(model.num_points3D())
    return {
        "registered": int(model.num_reg_images()),
        "models": n_models,
        "points": n_points,
        "observations": int(model.compute_num_observations()),
        "mean_reprojection_error_px": float(model.compute_mean_reprojection_error())
        if n_points
        else None,
        "mean_track_length": float(model.compute_mean_track_length()) if n_points else None,
        "camera": camera_to_intrinsics(camera) if camera is not None else None,
    }


def _report(
    names: list[str], params: SfmParams, timings: dict[str, float], **stats: Any
) -> SfmReport:
    registered = int(stats.get("registered", 0))
    return SfmReport(
        frames=len(names),
        registered=registered,
        registered_fraction=registered / len(names) if names else 0.0,
        models=int(stats.get("models", 0)),
        points=int(stats.get("points", 0)),
        observations=int(stats.get("observations", 0)),
        mean_reprojection_error_px=stats.get("mean_reprojection_error_px"),
        mean_track_length=stats.get("mean_track_length"),
        camera=stats.get("camera"),
        timings_s={k: round(v, 3) for k, v in timings.items()},
        params=dataclasses.asdict(params),
        misregistered=len(stats.get("misregistered_frames", [])),
        misregistered_frames=list(stats.get("misregistered_frames", [])),
        rolling_shutter=stats.get("rolling_shutter"),
    )


def _write_report(out_dir: Path, result: SfmResult) -> None:
    data = result.to_dict()
    (out_dir / "sfm_report.json").write_text(
        json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8"
    )


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
