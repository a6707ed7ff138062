"""Assembling a job's dataset (the assemble stage, `run_assemble`): merge the render shards'
LeRobot datasets in shard order with `lerobot.datasets.aggregate.aggregate_datasets`, then
write the dataset card (README.md with lineage: video sha256, scene, seeds, code version,
rubric, the splats it was rendered from, the replay gate); and the file listing and completion
manifest that tell readers the dataset is whole."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Protocol

import services
from services.core.errors import StageError
from services.core.manifest import Generation
from services.core.scene import SceneDescription
from services.dataset.writer import canonical_stats_json

COMPLETION_MANIFEST = "_dream_complete.json"
# The card's `renderer` line per splat source of the render stage.
RENDERERS = {
    "reconstruction": "Gaussian splats from the job's decomposed reconstruction",
    "mesh fallback": "Gaussian splats sampled from meshes (mesh fallback: no reconstruction)",
}


class DatasetGate(Protocol):
    """A check of the merged dataset (the replay gate): passed, a message a user can act on,
    and its JSON for the card."""

    @property
    def passed(self) -> bool: ...

    @property
    def message(self) -> str: ...

    def to_json(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class DatasetSummary:
    """What an assembled dataset holds."""

    root: Path
    repo_id: str
    episodes: int
    frames: int
    fps: int


def merge_shard_datasets(
    shard_roots: Sequence[Path], repo_id: str, out_root: Path
) -> DatasetSummary:
    """Aggregate shard datasets (in the given order) into out_root (replaced if present)."""
    # lerobot: heavy (torch, datasets), and the API imports this module for COMPLETION_MANIFEST.
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    if not shard_roots:
        raise ValueError("no shard datasets to merge")
    out_root = Path(out_root)
    if out_root.exists():
        shutil.rmtree(out_root)
    ids = [f"{repo_id}-shard{i:04d}" for i in range(len(shard_roots))]
    if len(shard_roots) == 1:
        shutil.copytree(shard_roots[0], out_root)
    else:
        aggregate_datasets(
            repo_ids=ids,
            aggr_repo_id=repo_id,
            roots=[Path(r) for r in shard_roots],
            aggr_root=out_root,
        )
        canonical_stats_json(out_root)
    meta = LeRobotDatasetMetadata(repo_id, root=out_root)
    return DatasetSummary(out_root, repo_id, meta.total_episodes, meta.total_frames, meta.fps)


def file_listing(root: Path) -> list[dict[str, Any]]:
    """Every file under root with its size and sha256, sorted by path."""
    out = []
    for path in sorted(p for p in Path(root).rglob("*") if p.is_file()):
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        out.append(
            {
                "path": path.relative_to(root).as_posix(),
                "size": path.stat().st_size,
                "sha256": digest,
            }
        )
    return out


def write_dataset_card(root: Path, summary: DatasetSummary, lineage: dict[str, Any]) -> Path:
    """README.md (a Hugging Face dataset card: YAML front matter + lineage as JSON)."""
    body = [
        "---",
        "license: cc-by-4.0",
        "task_categories: [robotics]",
        "tags: [LeRobot, DREAM, synthetic]",
        "---",
        "",
        f"# {summary.repo_id}",
        "",
        f"{summary.episodes} episodes, {summary.frames} frames at {summary.fps} fps, rendered by",
        "DREAM from one workspace video and one instruction (no teleoperation).",
        "",
        f"Instruction: {lineage.get('instruction', '')}",
        "",
        "## Lineage",
        "",
        "```json",
        json.dumps(lineage, indent=2, sort_keys=True),
        "```",
        "",
    ]
    path = Path(root) / "README.md"
    path.write_text("\n".join(body))
    return path


def completion_manifest(
    summary: DatasetSummary, prefix: str, files: list[dict[str, Any]]
) -> dict[str, Any]:
    """The object written last under the dataset prefix: the repo id, the prefix, counts and
    every file's digest (what the API's /dataset endpoint serves)."""
    return {
        "repo_id": summary.repo_id,
        "prefix": prefix,
        "episodes": summary.episodes,
        "frames": summary.frames,
        "fps": summary.fps,
        "files": files,
    }


def completion_manifest_bytes(manifest: dict[str, Any]) -> bytes:
    """The completion manifest as stored (indented JSON, newline-terminated)."""
    return (json.dumps(manifest, indent=2) + "\n").encode()


@dataclass(frozen=True)
class AssembleInputs:
    """The render shards' dataset roots in shard order, the merged dataset's id and root
    (replaced if present), and the job's lineage: its id, instruction, uploaded video, scene,
    goals and rubric (the task spec's JSON) and generation settings. splats: what the render
    stage rendered from ("reconstruction" or "mesh fallback"). replay_check: run on the merged
    dataset's root (the replay gate); a failed check fails the stage with its message."""

    shard_roots: Sequence[Path]
    repo_id: str
    out_dir: Path
    job_id: str
    instruction: str
    video: Path
    scene: SceneDescription
    goals: Sequence[str]
    rubric: dict[str, Any]
    generation: Generation
    splats: str = "mesh fallback"
    replay_check: Callable[[Path], DatasetGate] | None = None


def run_assemble(inputs: AssembleInputs) -> DatasetSummary:
    """The assemble stage: merge the shards into one dataset, run the replay check on it and
    write its card. Raises StageError with the gate's message when the check fails."""
    summary = merge_shard_datasets(inputs.shard_roots, inputs.repo_id, inputs.out_dir)
    gen = inputs.generation
    lineage = {
        "job": inputs.job_id,
        "instruction": inputs.instruction,
        "video_sha256": hashlib.sha256(Path(inputs.video).read_bytes()).hexdigest(),
        "scene": json.loads(inputs.scene.model_dump_json()),
        "goals": list(inputs.goals),
        "rubric": inputs.rubric,
        "seeds": {"generation": gen.seed},
        "generation": json.loads(gen.model_dump_json()),
        "code_version": getattr(services, "__version__", None) or _package_version(),
        "render_shards": len(inputs.shard_roots),
        "renderer": RENDERERS[inputs.splats],
    }
    gate = inputs.replay_check(summary.root) if inputs.replay_check is not None else None
    if gate is not None:
        lineage["replay_gate"] = gate.to_json()
    write_dataset_card(summary.root, summary, lineage)
    if gate is not None and not gate.passed:
        raise StageError(f"assemble: {gate.message}")
    return summary


def _package_version() -> str:
    try:
        return version("dream")
    except PackageNotFoundError:
        return "unknown"


__all__ = [
    "COMPLETION_MANIFEST",
    "RENDERERS",
    "AssembleInputs",
    "DatasetGate",
    "DatasetSummary",
    "completion_manifest",
    "completion_manifest_bytes",
    "file_listing",
    "merge_shard_datasets",
    "run_assemble",
    "write_dataset_card",
]
