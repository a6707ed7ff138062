"""Test-only stages of the fault suite (tests/integration/test_chaos.py, bench/faults.py): a
sharded episode stage and a dataset stage that gathers every episode, both deterministic from
the manifest's seed alone, so two jobs with one seed must publish byte-identical outputs."""

from __future__ import annotations

import hashlib
import json
import os
import time

import numpy as np

from services.core.errors import StageError
from services.workers.registry import ShardContext, ShardOutcome, register_stage

EPISODE_STAGE = "fault_episode"
DATASET_STAGE = "fault_dataset"
_STEPS = 10


def _work(ctx: ShardContext, what: str) -> None:
    """FAULT_SHARD_S seconds (default 1) of work in steps, each reported as progress: the
    points where a lost attempt learns it lost the shard."""
    seconds = float(os.environ.get("FAULT_SHARD_S", "1.0"))
    for step in range(_STEPS):
        ctx.progress(step / _STEPS, what)
        time.sleep(seconds / _STEPS)


@register_stage(EPISODE_STAGE, "one episode per shard: frames, then its metadata, from the seed")
def run_episode(ctx: ShardContext) -> ShardOutcome:
    rng = np.random.default_rng([ctx.manifest.generation.seed, ctx.shard])
    frames = rng.integers(0, 256, size=(8, 32, 32), dtype=np.uint8).tobytes()
    _work(ctx, "recording")
    # Two objects with work between them: a kill in between leaves half an episode staged.
    data = ctx.store.put_bytes(ctx.key("frames.bin"), frames)
    _work(ctx, "describing")
    meta = {"episode": ctx.shard, "frames": 8, "sha256": hashlib.sha256(frames).hexdigest()}
    info = ctx.store.put_bytes(ctx.key("meta.json"), json.dumps(meta, sort_keys=True).encode())
    return ShardOutcome(artifacts=[data, info], metrics={"episode": ctx.shard})


@register_stage(DATASET_STAGE, "concatenates every episode in order; fails on a missing one")
def run_dataset(ctx: ShardContext) -> ShardOutcome:
    episodes = ctx.stage_shards[EPISODE_STAGE]
    parts, index = [], []
    for shard in range(episodes):
        prefix = ctx.input_prefix(EPISODE_STAGE, shard)
        keys = ctx.store.list(prefix)
        if sorted(keys) != [prefix + "frames.bin", prefix + "meta.json"]:
            raise StageError(f"episode {shard} is incomplete: {keys}")
        frames = ctx.store.get_bytes(prefix + "frames.bin")
        meta = json.loads(ctx.store.get_bytes(prefix + "meta.json"))
        if meta["sha256"] != hashlib.sha256(frames).hexdigest():
            raise StageError(f"episode {shard}: frames and metadata come from different runs")
        parts.append(frames)
        index.append(meta)
    _work(ctx, "assembling")
    data = ctx.store.put_bytes(ctx.key("episodes.bin"), b"".join(parts))
    info = ctx.store.put_bytes(ctx.key("index.json"), json.dumps(index, sort_keys=True).encode())
    return ShardOutcome(artifacts=[data, info], metrics={"episodes": episodes})
