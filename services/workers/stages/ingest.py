"""Adapter of the `ingest` stage: the uploaded video in, sampled frames + probe report out
(jobs/{job}/ingest/0/{frames/, probe.json, frames.json, manifest.json})."""

from __future__ import annotations

import json

from services.reconstruction.frames import ingest_video
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("ingest", "probe the video, sample sharp frames, store frames + probe")
def run_ingest(ctx: ShardContext) -> ShardOutcome:
    video = ctx.workdir / "upload" / "video"
    ctx.store.get_file(ctx.upload_key, video)
    out_dir = ctx.workdir / "out"
    (out_dir / "frames").mkdir(parents=True)
    params = ctx.manifest.generation.ingest

    result = ingest_video(
        video,
        out_dir / "frames",
        params,
        progress=lambda done, total: ctx.progress(min(done / max(total, 1), 1.0), "decoding"),
    )
    # Reports live beside the frames directory, not inside it.
    for name in ("probe.json", "frames.json"):
        (out_dir / "frames" / name).replace(out_dir / name)
    (out_dir / "manifest.json").write_text(
        json.dumps(ctx.manifest.model_dump(mode="json"), indent=2, sort_keys=True)
    )
    artifacts = ctx.upload_dir(out_dir)
    report = result.report
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "probe": result.probe.to_dict(),
            "frames_kept": len(report.frames),
            "frames_decoded": report.decoded_frames,
            "rejected_blurry": len(report.rejected_blurry),
        },
    )
