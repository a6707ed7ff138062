"""Adapter of the `ingest` stage: the uploaded video in, sampled frames + probe report out
(jobs/{job}/ingest/0/{frames/, probe.json, frames.json, manifest.json})."""

from __future__ import annotations

import json

from services.reconstruction import frames
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("ingest", "probe the video, sample sharp frames, store frames + probe")
def run_ingest(ctx: ShardContext) -> ShardOutcome:
    video = ctx.workdir / "upload" / "video"
    ctx.store.get_file(ctx.upload_key, video)
    out_dir = ctx.workdir / "out"
    result = frames.run_ingest(
        video,
        out_dir,
        ctx.manifest.generation.ingest,
        progress=lambda done, total: ctx.progress(min(done / max(total, 1), 1.0), "decoding"),
    )
    (out_dir / "manifest.json").write_text(
        json.dumps(ctx.manifest.model_dump(mode="json"), indent=2, sort_keys=True)
    )
    return ShardOutcome(artifacts=ctx.upload_dir(out_dir), metrics=result.metrics)
