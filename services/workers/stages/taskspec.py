"""Adapter of the `taskspec` stage: the manifest's scene and instruction in, the validated task
specification out (jobs/{job}/taskspec/0/{spec.json, scene.json})."""

from __future__ import annotations

import json

from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("taskspec", "compose the scene, translate the instruction into goals + rubric")
def run_taskspec(ctx: ShardContext) -> ShardOutcome:
    from services.planner.taskspec.spec import build_task_spec
    from services.scene import compose_scene, validate_scene
    from services.settings import get_settings

    settings = ctx.settings or get_settings()
    ctx.progress(0.0, "composing the scene")
    scene = compose_scene(ctx.manifest)
    validate_scene(scene)
    ctx.progress(0.3, "translating the instruction")
    translator = getattr(settings, "taskspec_translator", None) or "offline"
    spec = build_task_spec(
        ctx.manifest.instruction, scene, translator=translator, settings=settings
    )
    spec_json = json.dumps(spec.to_json(), indent=2) + "\n"
    artifacts = [
        ctx.store.put_bytes(ctx.key("spec.json"), spec_json.encode()),
        ctx.store.put_bytes(
            ctx.key("scene.json"), (scene.model_dump_json(indent=2) + "\n").encode()
        ),
    ]
    ctx.progress(1.0, "task spec written")
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "goals": [str(g) for g in spec.goals],
            "translator": spec.translator,
            "rubric_stages": [stage.name for stage in spec.rubric.stages],
            "spec_key": ctx.key("spec.json"),
        },
    )
