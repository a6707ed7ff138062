"""Unit tests of the job DAG model (services/core/dag.py): planning, validation, the stage
state machine, node serialisation and object keys."""

from __future__ import annotations

import json

import pytest

from services.core.dag import (
    OBJECT_STAGE,
    PIPELINE,
    STAGE_TRANSITIONS,
    DagNode,
    Queue,
    StageState,
    can_transition,
    plan_job_dag,
    stage_key,
    validate_dag,
)
from services.core.manifest import Generation


def make_node(stage: str, *after: str, shards: int = 1, queue: Queue = Queue.TAMP) -> DagNode:
    return DagNode(stage, queue, tuple(after), shards)


# --- plan_job_dag -----------------------------------------------------------------------------


def test_full_plan_lists_every_pipeline_stage_in_order():
    nodes = plan_job_dag(Generation(), object_videos=1)
    assert [n.stage for n in nodes] == [s.stage for s in PIPELINE]
    assert [n.after for n in nodes] == [s.after for s in PIPELINE]


def test_object_stage_fans_out_per_object_video_and_is_left_out_without_one():
    nodes = {n.stage: n for n in plan_job_dag(Generation(), object_videos=3)}
    assert nodes["object"].shards == 3 and nodes["object"].queue == Queue.RECONSTRUCTION
    assert "object" in nodes["decompose"].after and "object" in nodes["taskspec"].after
    plain = plan_job_dag(Generation())
    assert "object" not in {n.stage for n in plain}
    assert all("object" not in n.after for n in plain)
    assert [n.stage for n in plain] == [s.stage for s in PIPELINE if s.stage != "object"]


@pytest.mark.parametrize(
    ("source_demos", "target_demos", "expected"),
    [
        (50, 1000, {"tamp": 5, "augment": 10, "render": 20}),
        (51, 1001, {"tamp": 6, "augment": 11, "render": 21}),
        (1, 1, {"tamp": 1, "augment": 1, "render": 1}),
        (10, 100, {"tamp": 1, "augment": 1, "render": 2}),
    ],
)
def test_shard_counts_follow_the_work_per_shard(source_demos, target_demos, expected):
    nodes = plan_job_dag(Generation(source_demos=source_demos, target_demos=target_demos))
    shards = {n.stage: n.shards for n in nodes}
    assert {k: shards[k] for k in expected} == expected
    single = {k: v for k, v in shards.items() if k not in expected}
    assert set(single.values()) == {1}


def test_until_taskspec_keeps_only_ingest_and_taskspec():
    nodes = plan_job_dag(Generation(until="taskspec"))
    assert [n.stage for n in nodes] == ["ingest", "taskspec"]


def test_until_tamp_keeps_its_ancestors_in_pipeline_order():
    nodes = plan_job_dag(Generation(until="tamp", source_demos=50))
    assert [n.stage for n in nodes] == [
        "ingest", "reconstruct", "align", "taskspec", "decompose", "tamp"]
    assert nodes[-1].shards == 5


def test_until_decompose_keeps_the_taskspec_whose_scene_it_reads():
    """decompose cuts the scene's objects out of the splat (taskspec's scene.json): a job
    stopped after it still plans taskspec, and decompose waits for it."""
    nodes = {n.stage: n for n in plan_job_dag(Generation(until="decompose"))}
    assert set(nodes) == {"ingest", "reconstruct", "align", "taskspec", "decompose"}
    assert "taskspec" in nodes["decompose"].after


def test_until_ingest_is_a_single_root():
    [only] = plan_job_dag(Generation(until="ingest"))
    assert only == DagNode("ingest", Queue.INGEST, (), 1)


# --- validate_dag -----------------------------------------------------------------------------


def test_validate_accepts_a_diamond():
    validate_dag([make_node("a"), make_node("b", "a"), make_node("c", "a"),
                  make_node("d", "b", "c")])


def test_validate_rejects_duplicate_names():
    with pytest.raises(ValueError, match="unique"):
        validate_dag([make_node("a"), make_node("a")])


def test_validate_rejects_unknown_dependency():
    with pytest.raises(ValueError, match=r"stage b depends on \['ghost'\]"):
        validate_dag([make_node("a"), make_node("b", "a", "ghost")])


@pytest.mark.parametrize(
    "nodes",
    [
        [make_node("a", "b"), make_node("b", "a")],
        [make_node("a", "a")],
        [make_node("root"), make_node("a", "root", "c"), make_node("b", "a"),
         make_node("c", "b")],
    ],
    ids=["two-cycle", "self-loop", "three-cycle"],
)
def test_validate_rejects_cycles(nodes):
    with pytest.raises(ValueError, match="do not precede"):
        validate_dag(nodes)


def test_dag_node_needs_a_shard():
    with pytest.raises(ValueError, match="at least one shard"):
        make_node("a", shards=0)


# --- stage state machine ----------------------------------------------------------------------

S = StageState
ALLOWED = {
    (S.PENDING, S.QUEUED), (S.PENDING, S.FAILED), (S.PENDING, S.CANCELLED),
    (S.QUEUED, S.RUNNING), (S.QUEUED, S.FAILED), (S.QUEUED, S.CANCELLED),
    (S.RUNNING, S.SUCCEEDED), (S.RUNNING, S.FAILED), (S.RUNNING, S.CANCELLED),
    (S.RUNNING, S.QUEUED),
    (S.FAILED, S.QUEUED), (S.FAILED, S.PENDING),
    (S.CANCELLED, S.QUEUED), (S.CANCELLED, S.PENDING),
}


@pytest.mark.parametrize("current", list(StageState))
@pytest.mark.parametrize("new", list(StageState))
def test_can_transition_table(current, new):
    assert can_transition(current, new) is ((current, new) in ALLOWED)


def test_succeeded_is_final_and_every_state_has_a_row():
    assert set(STAGE_TRANSITIONS) == set(StageState)
    assert STAGE_TRANSITIONS[S.SUCCEEDED] == frozenset()


def test_can_transition_accepts_stored_strings():
    assert can_transition("running", S.SUCCEEDED)
    assert not can_transition("succeeded", S.QUEUED)
    with pytest.raises(ValueError):
        can_transition("exploded", S.QUEUED)


# --- DagNode serialisation and keys -----------------------------------------------------------


def test_dag_node_round_trips_through_json():
    node = DagNode("tamp", Queue.TAMP, ("decompose", "taskspec"), 5)
    data = node.to_dict()
    assert data == {"stage": "tamp", "queue": "tamp", "after": ["decompose", "taskspec"],
                    "shards": 5}
    assert type(data["queue"]) is str
    assert DagNode.from_dict(json.loads(json.dumps(data))) == node


def test_full_plan_round_trips():
    nodes = plan_job_dag(Generation(source_demos=30, target_demos=250))
    assert [DagNode.from_dict(n.to_dict()) for n in nodes] == nodes


def test_from_dict_rejects_unknown_queue():
    with pytest.raises(ValueError):
        DagNode.from_dict({"stage": "x", "queue": "nowhere", "after": [], "shards": 1})


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("j1", "tamp", 3), "jobs/j1/tamp/3"),
        (("j1", "tamp", 0, "out.txt"), "jobs/j1/tamp/0/out.txt"),
        (("j1", "render", 12, "frames", "0001.png"), "jobs/j1/render/12/frames/0001.png"),
        (("j1", "ingest", 0, ""), "jobs/j1/ingest/0"),
    ],
)
def test_stage_key_format(args, expected):
    assert stage_key(*args) == expected


def test_until_names_every_pipeline_stage_a_job_can_stop_after():
    """`generation.until` (the manifest's StageName) and the DAG list the same stages; the
    per-object `object` stage is not a place to stop."""
    from typing import get_args

    from services.core.manifest import StageName

    stages = [s.stage for s in PIPELINE if s.stage != OBJECT_STAGE]
    assert list(get_args(StageName)) == stages
