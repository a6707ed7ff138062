"""A contact sheet of a LeRobot dataset: the first, middle and last frame of an episode for
each camera, in one PNG (what `make demo` shows at the end)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_contact_sheet(
    root: Path, repo_id: str, out: Path, *, episode: int = 0
) -> tuple[int, int, Path]:
    """Load the dataset at `root`, write the sheet to `out`; returns (episodes, frames, out).
    Rows: cameras (front, wrist); columns: first / middle / last frame of `episode`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from PIL import Image

    ds = LeRobotDataset(repo_id, root=root)
    start = int(ds.meta.episodes["dataset_from_index"][episode])
    stop = int(ds.meta.episodes["dataset_to_index"][episode])
    picks = [start, (start + stop - 1) // 2, stop - 1]
    rows = []
    for key in ("observation.images.front", "observation.images.wrist"):
        tiles = []
        for i in picks:
            chw = ds[i][key].numpy()
            tiles.append((np.clip(chw.transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8))
        rows.append(np.concatenate(tiles, axis=1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)
    return ds.num_episodes, ds.num_frames, out


__all__ = ["write_contact_sheet"]
