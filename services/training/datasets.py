"""The datasets of a fine-tune run: what each one is (robot, fps, cameras, state and action
features, from meta/info.json), whether they may be trained on together, and merging them with
lerobot's `aggregate_datasets` (tasks and stats recomputed across datasets)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.core.errors import InvalidInput


class IncompatibleDatasets(InvalidInput):
    """The selected datasets differ in robot, fps, cameras or state/action spaces; the message
    names the first difference and the two datasets."""


@dataclass(frozen=True)
class DatasetInfo:
    """What must agree between datasets trained on together. `cameras` maps each image
    feature to its (height, width, channels); `state`/`action` are (names, shape)."""

    name: str
    robot_type: str | None
    fps: int
    cameras: dict[str, tuple[int, ...]]
    state: tuple[tuple[str, ...], tuple[int, ...]] | None
    action: tuple[tuple[str, ...], tuple[int, ...]]
    episodes: int
    frames: int
    # Any other recorded feature (observation.environment_state, ...) with its shape.
    others: dict[str, tuple[int, ...]] = field(default_factory=dict)


# lerobot's bookkeeping columns, present in every dataset.
_INDEX_FEATURES = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def _feature(spec: dict[str, Any]) -> tuple[tuple[str, ...], tuple[int, ...]]:
    names = spec.get("names") or []
    if isinstance(names, dict):  # lerobot allows {"motors": [...]}
        names = [n for group in names.values() for n in group]
    return tuple(str(n) for n in names), tuple(int(s) for s in spec["shape"])


def read_dataset_info(root: str | Path, name: str = "") -> DatasetInfo:
    """The DatasetInfo of the LeRobot v3.0 dataset at `root` (its meta/info.json)."""
    info = json.loads((Path(root) / "meta" / "info.json").read_text())
    return dataset_info(info, name or str(root))


def dataset_info(info: dict[str, Any], name: str) -> DatasetInfo:
    """The DatasetInfo of a parsed LeRobot meta/info.json."""
    features = info["features"]
    cameras = {
        key: tuple(int(s) for s in spec["shape"])
        for key, spec in sorted(features.items())
        if spec.get("dtype") in ("video", "image")
    }
    state = _feature(features["observation.state"]) if "observation.state" in features else None
    return DatasetInfo(
        name=name,
        robot_type=info.get("robot_type"),
        fps=int(info["fps"]),
        cameras=cameras,
        state=state,
        action=_feature(features["action"]),
        episodes=int(info.get("total_episodes", 0)),
        frames=int(info.get("total_frames", 0)),
        others={
            key: tuple(int(s) for s in spec["shape"])
            for key, spec in sorted(features.items())
            if key not in cameras
            and key not in _INDEX_FEATURES
            and key not in ("observation.state", "action")
        },
    )


def _difference(a: DatasetInfo, b: DatasetInfo) -> str | None:
    if a.robot_type != b.robot_type:
        return f"robot {a.robot_type!r} vs {b.robot_type!r}"
    if a.fps != b.fps:
        return f"fps {a.fps} vs {b.fps}"
    if set(a.cameras) != set(b.cameras):
        return f"cameras {sorted(a.cameras)} vs {sorted(b.cameras)}"
    for key in a.cameras:
        if a.cameras[key] != b.cameras[key]:
            return f"camera {key} shape {list(a.cameras[key])} vs {list(b.cameras[key])}"
    if a.state != b.state:
        return f"state {_describe(a.state)} vs {_describe(b.state)}"
    if a.action != b.action:
        return f"action space {_describe(a.action)} vs {_describe(b.action)}"
    if a.others != b.others:
        only = sorted(set(a.others) ^ set(b.others)) or sorted(
            k for k in a.others if a.others[k] != b.others[k]
        )
        return f"features {only}: {a.others} vs {b.others}"
    return None


def _describe(feature: tuple[tuple[str, ...], tuple[int, ...]] | None) -> str:
    if feature is None:
        return "none"
    names, shape = feature
    return f"{list(names)} (shape {list(shape)})"


def check_compatible(infos: Sequence[DatasetInfo]) -> None:
    """Raises IncompatibleDatasets naming the first difference between the first dataset and
    another one; nothing for zero or one dataset."""
    for other in infos[1:]:
        diff = _difference(infos[0], other)
        if diff is not None:
            raise IncompatibleDatasets(
                f"datasets {infos[0].name} and {other.name} cannot be trained on together: "
                f"{diff}",
                errors=[{"path": "selector", "message": diff}],
            )


def merge_datasets(roots: Sequence[Path], repo_id: str, out_root: Path) -> DatasetInfo:
    """Merge the datasets at `roots` (in order) into `out_root` (replaced if present) with
    lerobot's aggregate_datasets after checking they are compatible; one dataset is copied."""
    # lerobot pulls torch and datasets: the API imports this package for the checks only.
    from lerobot.datasets.aggregate import aggregate_datasets

    if not roots:
        raise ValueError("no datasets to merge")
    check_compatible([read_dataset_info(r) for r in roots])
    out_root = Path(out_root)
    if out_root.exists():
        shutil.rmtree(out_root)
    out_root.parent.mkdir(parents=True, exist_ok=True)
    if len(roots) == 1:
        shutil.copytree(roots[0], out_root)
    else:
        aggregate_datasets(
            repo_ids=[f"{repo_id}-part{i:04d}" for i in range(len(roots))],
            aggr_repo_id=repo_id,
            roots=[Path(r) for r in roots],
            aggr_root=out_root,
        )
    return read_dataset_info(out_root, repo_id)
