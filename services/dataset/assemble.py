"""Assembling a job's dataset: merge the render shards' LeRobot datasets in shard order with
`lerobot.datasets.aggregate.aggregate_datasets`, then write the dataset card (README.md with
lineage: video sha256, scene, seeds, code version, rubric, costs) and, last, the completion
manifest that tells readers the dataset is whole."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

COMPLETION_MANIFEST = "_dream_complete.json"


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


def completion_manifest(summary: DatasetSummary, files: list[dict[str, Any]]) -> dict[str, Any]:
    """The object written last under the dataset prefix: counts and every file's digest."""
    return {
        "repo_id": summary.repo_id,
        "episodes": summary.episodes,
        "frames": summary.frames,
        "fps": summary.fps,
        "files": files,
    }


__all__ = [
    "COMPLETION_MANIFEST",
    "DatasetSummary",
    "completion_manifest",
    "file_listing",
    "merge_shard_datasets",
    "write_dataset_card",
]
