"""Adapter of the `publish` stage: the assembled dataset (jobs/{job}/assemble/0/dataset/) is
copied to datasets/{tenant}/{job}/ and the completion manifest is written last, so a reader
that sees it knows every file is in place."""

from __future__ import annotations

from services.core.errors import StageError
from services.dataset import publish
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("publish", "copy the dataset to datasets/{tenant}/{job}/, manifest last")
def run_publish(ctx: ShardContext) -> ShardOutcome:
    source = f"jobs/{ctx.job_id}/assemble/0/dataset/"
    dest = f"datasets/{ctx.tenant_id}/{ctx.job_id}/"
    ctx.store.delete_prefix(dest)
    local = ctx.workdir / "dataset"
    if not ctx.download_prefix(source, local):
        raise StageError("publish: the assembled dataset is missing")
    result = publish.run_publish(publish.PublishInputs(local, f"dream/{ctx.job_id}", dest))
    artifacts = [ctx.store.put_file(dest + f["path"], local / f["path"]) for f in result.files]
    # Written last: a reader that sees it knows every file above is in place.
    artifacts.append(ctx.store.put_bytes(dest + result.manifest_name, result.manifest_bytes))
    manifest = result.manifest
    return ShardOutcome(
        artifacts=artifacts,
        metrics={"prefix": dest, "episodes": manifest["episodes"], "frames": manifest["frames"]},
    )
