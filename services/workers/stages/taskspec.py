"""Adapter of the `taskspec` stage: the manifest's scene and instruction in, the validated task
specification out (jobs/{job}/taskspec/0/{spec.json, scene.json}); and reading them back, as
the later stages do."""

from __future__ import annotations

import json

from services.core.scene import SceneDescription
from services.planner.taskspec import spec as taskspec
from services.settings import get_settings
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("taskspec", "compose the scene, translate the instruction into goals + rubric")
def run_taskspec(ctx: ShardContext) -> ShardOutcome:
    settings = ctx.settings or get_settings()
    translator = getattr(settings, "taskspec_translator", None) or "offline"
    result = taskspec.run_taskspec(
        taskspec.TaskspecInputs(ctx.manifest),
        taskspec.TaskspecParams(translator=translator, settings=settings),
        progress=ctx.progress,
    )
    artifacts = [ctx.store.put_bytes(ctx.key(name), data) for name, data in result.files().items()]
    spec = result.spec
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "goals": [str(g) for g in spec.goals],
            "translator": spec.translator,
            "rubric_stages": [stage.name for stage in spec.rubric.stages],
            "spec_key": ctx.key("spec.json"),
        },
    )


def load_scene_and_spec(ctx: ShardContext) -> tuple[SceneDescription, taskspec.TaskSpec]:
    """The scene and the task spec the job's taskspec stage wrote (the spec re-validated
    against the scene)."""
    prefix = ctx.input_prefix("taskspec")
    scene = SceneDescription.model_validate_json(ctx.store.get_bytes(prefix + "scene.json"))
    spec = taskspec.task_spec_from_json(
        json.loads(ctx.store.get_bytes(prefix + "spec.json")), scene
    )
    return scene, spec
