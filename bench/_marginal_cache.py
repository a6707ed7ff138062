"""The reconstructed scene bench/marginal.py renders: the job pipeline's own reconstruct ->
align -> decompose run with a given splat preset on an ingested capture (frames, manifest,
stills, scene), built once and cached under build/bench/cache/<key>/ keyed by a hash of those
inputs and the preset (training a `default` splat takes minutes; the marginal bench measures
what comes after it)."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "build" / "bench" / "cache"


def inputs_key(frames: Path, manifest: Path, stills: dict[str, Path], scene: Path, preset: str):
    h = hashlib.sha256(preset.encode())
    for p in [*sorted(frames.iterdir()), manifest, scene, *(stills[k] for k in sorted(stills))]:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def build_decomposition(
    frames: Path, manifest: Path, stills: dict[str, Path], scene: Path, preset: str = "default"
) -> tuple[Path, dict]:
    """The decomposition directory (load_decomposition reads it) and its build report; built
    on the first call, reused after (the report says how long the build took)."""
    from services.core.manifest import parse_manifest
    from services.core.scene import SceneDescription
    from services.reconstruction import run as rec
    from services.reconstruction.sfm import load_sfm_result
    from services.reconstruction.splat import SplatTrainParams

    key = inputs_key(frames, manifest, stills, scene, preset)
    out = CACHE / f"decomposition-{preset}-{key}"
    report_path = out / "cache_report.json"
    if report_path.exists():
        return out / "decompose", json.loads(report_path.read_text()) | {"cached": True}
    work = CACHE / f"building-{key}"
    shutil.rmtree(work, ignore_errors=True)
    m = parse_manifest(manifest.read_text())
    t0 = time.perf_counter()
    r = rec.run_reconstruct(
        rec.ReconstructInputs(frames, m, work / "rec", stills),
        rec.ReconstructParams(SplatTrainParams.preset(preset)),
    )
    if not r.success:
        raise RuntimeError(r.reason)
    reconstruct_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    a = rec.run_align(
        rec.AlignInputs(
            load_sfm_result(work / "rec" / "sfm", frames),
            work / "rec" / "splat" / "splat.ply",
            m,
            work / "align",
            stills,
        )
    )
    if not a.success:
        raise RuntimeError(a.reason)
    align_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    d = rec.run_decompose(
        rec.DecomposeInputs(
            work / "align" / "splat_robot.ply",
            SceneDescription.model_validate_json(scene.read_text()),
            m,
            work / "decompose",
            fixed_still=stills.get("fixed"),
        )
    )
    if not d.success:
        raise RuntimeError(d.reason)
    report = {
        "preset": preset,
        "key": key,
        "frames": len(list(frames.iterdir())),
        "reconstruct_s": reconstruct_s,
        "align_s": align_s,
        "decompose_s": time.perf_counter() - t0,
        "gaussians": r.splat.n_gaussians,
        "heldout_psnr_db": r.splat.heldout_psnr,
        "capture_view_psnr_db": d.capture_view_psnr_db,
    }
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    shutil.move(str(work / "decompose"), str(out / "decompose"))
    shutil.rmtree(work, ignore_errors=True)
    report_path.write_text(json.dumps(report, indent=2, default=float) + "\n")
    return out / "decompose", report | {"cached": False}


DEMO_JOB = ROOT / "build" / "demo" / "run" / "store"
# Where each example's embedded run lives: `make demo` writes BlockIntoBowl's; FruitPacking's
# comes from `dream capture synth --scene examples/fruit_packing/scene.json --out
# build/fruit/capture --seed 0 --frames 120` and `dream run build/fruit/capture/capture.mp4
# --manifest build/fruit/capture/manifest.json --workdir build/fruit/run --until decompose
# --splat-preset demo` (README "Benchmarks").
RUN_STORES = {
    "block_into_bowl": DEMO_JOB,
    "fruit_packing": ROOT / "build" / "fruit" / "run" / "store",
}


def demo_capture_inputs(
    store: Path = DEMO_JOB,
) -> tuple[Path, Path, dict[str, Path], Path] | None:
    """An embedded run's capture as ingested (by default the demo run's BlockIntoBowl, which
    make demo wrote): frames, manifest, stills, scene.json; None when there is no such run."""
    jobs = sorted((store / "jobs").glob("*/ingest/0/frames")) if store.exists() else []
    if not jobs:
        return None
    job = jobs[0].parents[2]
    ups = sorted((store / "uploads").glob(f"*/{job.name}/stills"))
    stills = {}
    if ups:
        for kind in ("fixed", "wrist"):
            p = ups[0] / f"{kind}_still"
            if p.exists():
                stills[kind] = p
    return (
        job / "ingest" / "0" / "frames",
        job / "ingest" / "0" / "manifest.json",
        stills,
        job / "taskspec" / "0" / "scene.json",
    )


if __name__ == "__main__":
    got = demo_capture_inputs()
    if got is None:
        raise SystemExit("no demo run under build/demo/run (make demo)")
    path, rep = build_decomposition(*got)
    print(path, json.dumps(rep, default=float))
