"""Test-only stages, registered into worker processes through DREAM_EXTRA_STAGE_MODULES: a slow
shard (to kill a worker mid-run), a poison shard (kills its own process), and a fan-out/fan-in
pair that records every run so a double fan-in would show."""

from __future__ import annotations

import os
import signal
import time
import uuid

from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("debug_sleep", "sleeps DEBUG_SLEEP_S seconds, then writes one object")
def run_sleep(ctx: ShardContext) -> ShardOutcome:
    seconds = float(os.environ.get("DEBUG_SLEEP_S", "4"))
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        ctx.progress(1 - (deadline - time.monotonic()) / seconds, "sleeping")
        time.sleep(0.1)
    info = ctx.store.put_bytes(ctx.key("out.txt"), f"shard {ctx.shard}\n".encode())
    return ShardOutcome(artifacts=[info], metrics={"slept_s": seconds})


@register_stage("debug_poison", "kills the process that runs it, every time")
def run_poison(ctx: ShardContext) -> ShardOutcome:
    os.kill(os.getpid(), signal.SIGKILL)
    raise AssertionError("unreachable")


@register_stage("debug_fanout", "writes one small object per shard")
def run_fanout(ctx: ShardContext) -> ShardOutcome:
    info = ctx.store.put_bytes(ctx.key("part.txt"), f"{ctx.shard}\n".encode())
    return ShardOutcome(artifacts=[info])


@register_stage("debug_collect", "lists its inputs and records each run under runs/")
def run_collect(ctx: ShardContext) -> ShardOutcome:
    upstream = os.environ.get("DEBUG_COLLECT_FROM", "debug_fanout")
    keys = ctx.store.list(f"jobs/{ctx.job_id}/{upstream}/")
    summary = ctx.store.put_bytes(ctx.key("inputs.txt"), "\n".join(keys).encode())
    ctx.store.put_bytes(ctx.key("runs", uuid.uuid4().hex), b"run\n")
    return ShardOutcome(artifacts=[summary], metrics={"inputs": len(keys)})


@register_stage("debug_gate", "fails until the object jobs/{job}/gate/open exists")
def run_gate(ctx: ShardContext) -> ShardOutcome:
    from services.core.errors import StageError

    if not ctx.store.exists(f"jobs/{ctx.job_id}/gate/open"):
        raise StageError("gate is closed")
    info = ctx.store.put_bytes(ctx.key("passed.txt"), b"ok\n")
    return ShardOutcome(artifacts=[info])


@register_stage("debug_attempt", "a.txt, DEBUG_SLEEP_S of sleep, b.txt: both name the attempt")
def run_attempt(ctx: ShardContext) -> ShardOutcome:
    seconds = float(os.environ.get("DEBUG_SLEEP_S", "4"))
    mark = f"attempt {ctx.attempt} pid {os.getpid()}\n".encode()
    first = ctx.store.put_bytes(ctx.key("a.txt"), mark)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        ctx.progress(1 - (deadline - time.monotonic()) / seconds, "sleeping")
        time.sleep(0.1)
    second = ctx.store.put_bytes(ctx.key("b.txt"), mark)
    return ShardOutcome(artifacts=[first, second], metrics={"attempt": ctx.attempt})
