"""The job DAG model: the pipeline's stages, their queues, dependencies and fan-out, and the
state machines of jobs and stage shards. Pure data; the orchestrator persists and advances it."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any

from services.core.manifest import Generation


class Queue(StrEnum):
    """One queue per stage family; one worker pool per queue, each scales horizontally."""

    INGEST = "ingest"
    RECONSTRUCTION = "reconstruction"
    TASKSPEC = "taskspec"
    TAMP = "tamp"
    AUGMENT = "augment"
    RENDER = "render"
    ASSEMBLE = "assemble"
    FINETUNE = "finetune"


class StageState(StrEnum):
    PENDING = "pending"  # waiting for its inputs
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class JobState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


TERMINAL_STAGE_STATES = frozenset({StageState.SUCCEEDED, StageState.FAILED, StageState.CANCELLED})
TERMINAL_JOB_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})

# Legal stage transitions. FAILED/CANCELLED -> QUEUED is the explicit retry path.
STAGE_TRANSITIONS: dict[StageState, frozenset[StageState]] = {
    StageState.PENDING: frozenset({StageState.QUEUED, StageState.FAILED, StageState.CANCELLED}),
    StageState.QUEUED: frozenset({StageState.RUNNING, StageState.FAILED, StageState.CANCELLED}),
    StageState.RUNNING: frozenset(
        {StageState.SUCCEEDED, StageState.FAILED, StageState.CANCELLED, StageState.QUEUED}
    ),
    StageState.SUCCEEDED: frozenset(),
    StageState.FAILED: frozenset({StageState.QUEUED, StageState.PENDING}),
    StageState.CANCELLED: frozenset({StageState.QUEUED, StageState.PENDING}),
}


def can_transition(current: StageState, new: StageState) -> bool:
    return new in STAGE_TRANSITIONS[StageState(current)]


@dataclass(frozen=True)
class DagNode:
    """One stage of a job: `shards` copies run in parallel once every stage in `after` is done."""

    stage: str
    queue: Queue
    after: tuple[str, ...]
    shards: int

    def __post_init__(self) -> None:
        if self.shards < 1:
            raise ValueError(f"stage {self.stage} needs at least one shard")

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["queue"] = str(self.queue)
        data["after"] = list(self.after)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DagNode:
        return cls(data["stage"], Queue(data["queue"]), tuple(data["after"]), int(data["shards"]))


@dataclass(frozen=True)
class PipelineStage:
    stage: str
    queue: Queue
    after: tuple[str, ...]
    shard_count: Callable[[Generation], int]


# Work per shard; chosen so a shard is minutes, not hours, on one core.
SOURCE_DEMOS_PER_TAMP_SHARD = 10
TARGET_DEMOS_PER_AUGMENT_SHARD = 100
# Augment shard a runs trials [a * T, (a + 1) * T) (T: generation.augment_trials_per_shard, by
# default TRIALS_PER_AUGMENT_SHARD); the stage is elastic: the orchestrator adds shards until
# enough trials were accepted or MAX_TRIALS_PER_TARGET x target were run.
TRIALS_PER_AUGMENT_SHARD = 100
MAX_TRIALS_PER_TARGET = 4
ELASTIC_STAGES = frozenset({"augment"})


def augment_trials_per_shard(generation: Generation) -> int:
    """Trials per augment shard of a job: generation.augment_trials_per_shard, but no more
    than 1.25 x target_demos (a 10-demo job does not run 100 trials before it can stop). A
    function of the job alone, so trial ranges never depend on the shard count."""
    return max(
        1, min(generation.augment_trials_per_shard, math.ceil(1.25 * generation.target_demos))
    )


def augment_extension(
    *,
    target: int,
    shards: int,
    accepted: int,
    trials: int,
    trials_per_shard: int = TRIALS_PER_AUGMENT_SHARD,
) -> int | str:
    """What the elastic augment stage needs after its `shards` finished `trials` trials
    with `accepted` accepted: 0 when target is met, a number of shards to add (sized by
    the acceptance rate so far, within the trial budget), or the reason to fail the job."""
    if accepted >= target:
        return 0
    budget = max(MAX_TRIALS_PER_TARGET * target, trials_per_shard)
    if trials >= budget:
        rate = accepted / trials if trials else 0.0
        return (
            f"augmentation accepted {accepted} of {trials} trials ({rate:.1%}), fewer than the "
            f"{target} demos asked for; the trial budget ({budget}) is spent"
        )
    rate = max(accepted / trials if trials else 0.0, 0.05)
    need = math.ceil((target - accepted) / rate / trials_per_shard)
    room = math.ceil((budget - trials) / trials_per_shard)
    return max(1, min(need, room))


EPISODES_PER_RENDER_SHARD = 50


def _one(_: Generation) -> int:
    return 1


# The `object` stage: one shard per uploaded object video (object_video.<name>), reconstructed
# before `decompose` and `taskspec`; a job without object videos has no such node.
OBJECT_STAGE = "object"


def _object_videos(_: Generation) -> int:
    return 0  # the count comes from the upload: plan_job_dag(object_videos=...)


PIPELINE: tuple[PipelineStage, ...] = (
    PipelineStage(OBJECT_STAGE, Queue.RECONSTRUCTION, (), _object_videos),
    PipelineStage("ingest", Queue.INGEST, (), _one),
    PipelineStage("reconstruct", Queue.RECONSTRUCTION, ("ingest",), _one),
    PipelineStage("align", Queue.RECONSTRUCTION, ("reconstruct",), _one),
    PipelineStage("taskspec", Queue.TASKSPEC, ("ingest", OBJECT_STAGE), _one),
    # decompose reads taskspec's scene.json (which objects to cut out of the splat)
    PipelineStage("decompose", Queue.RECONSTRUCTION, ("align", "taskspec", OBJECT_STAGE), _one),
    PipelineStage(
        "tamp",
        Queue.TAMP,
        ("decompose", "taskspec"),
        lambda g: math.ceil(g.source_demos / SOURCE_DEMOS_PER_TAMP_SHARD),
    ),
    PipelineStage(
        "augment",
        Queue.AUGMENT,
        ("tamp",),
        lambda g: math.ceil(g.target_demos / TARGET_DEMOS_PER_AUGMENT_SHARD),
    ),
    PipelineStage(
        "render",
        Queue.RENDER,
        ("augment",),
        lambda g: math.ceil(g.target_demos / EPISODES_PER_RENDER_SHARD),
    ),
    PipelineStage("assemble", Queue.ASSEMBLE, ("render",), _one),
    PipelineStage("publish", Queue.ASSEMBLE, ("assemble",), _one),
)


def validate_dag(nodes: Sequence[DagNode]) -> None:
    """Raises ValueError unless names are unique, dependencies exist and there is no cycle."""
    names = [n.stage for n in nodes]
    if len(set(names)) != len(names):
        raise ValueError("stage names in a DAG must be unique")
    known: set[str] = set()
    for node in nodes:  # nodes must be listed in a topological order
        missing = [d for d in node.after if d not in known]
        if missing:
            raise ValueError(f"stage {node.stage} depends on {missing} which do not precede it")
        known.add(node.stage)


def plan_job_dag(
    generation: Generation,
    pipeline: Iterable[PipelineStage] = PIPELINE,
    *,
    object_videos: int = 0,
) -> list[DagNode]:
    """The DAG of one job, in topological order, cut to the ancestors of `generation.until`.
    object_videos: shards of the `object` stage (one per uploaded object video); with none
    the stage is left out and nothing waits for it."""
    stages = [
        PipelineStage(s.stage, s.queue, s.after, lambda _g, n=object_videos: n)
        if s.stage == OBJECT_STAGE
        else s
        for s in pipeline
        if s.stage != OBJECT_STAGE or object_videos > 0
    ]
    if object_videos <= 0:
        stages = [
            PipelineStage(
                s.stage, s.queue, tuple(a for a in s.after if a != OBJECT_STAGE), s.shard_count
            )
            for s in stages
        ]
    by_name = {s.stage: s for s in stages}
    keep = set(by_name)
    if generation.until is not None:
        keep = set()
        frontier = [generation.until]
        while frontier:
            name = frontier.pop()
            if name not in keep:
                keep.add(name)
                frontier.extend(by_name[name].after)
    nodes = [
        DagNode(s.stage, s.queue, s.after, s.shard_count(generation))
        for s in stages
        if s.stage in keep
    ]
    validate_dag(nodes)
    return nodes


def stage_key(job_id: str, stage: str, shard: int, *parts: str) -> str:
    """The deterministic object key of a stage shard's output: jobs/{job}/{stage}/{shard}/..."""
    return "/".join([f"jobs/{job_id}/{stage}/{shard}", *parts]).rstrip("/")
