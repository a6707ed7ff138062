"""The replay policy: a dataset episode's recorded actions played from its recorded initial
layout through the closed-loop evaluator, comparing each observation it is given with the
recorded one. Over a dataset's episodes it is the check that actions, observations and the
evaluator agree (an action one frame off the observations drifts from the recording at once),
run as the `assemble` stage's replay gate."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from services.core.dataset_format import (
    ACTION,
    ENVIRONMENT_STATE,
    EPISODE_METADATA_COLUMNS,
    STATE,
)
from services.training.evaluate import ClosedLoop, EpisodeResult, EvaluationReport, Layout, Twin

# Defaults of the gate: the replay success rate a dataset must reach, and how far (radians)
# a replayed arm joint may drift from the recorded observation.state before the episode fails.
REPLAY_THRESHOLD = 0.98
STATE_TOLERANCE_RAD = 0.01


@dataclass(frozen=True)
class RecordedEpisode:
    """One dataset episode: actions (T, n_action) and observation.state (T, n_state) rows,
    observation.environment_state (T, 7 O) when the dataset has it, and its DREAM metadata
    (trial, seed, initial_layout)."""

    index: int
    actions: npt.NDArray[np.float32]
    states: npt.NDArray[np.float32]
    environment_states: npt.NDArray[np.float32] | None
    metadata: dict[str, Any]

    @property
    def layout(self) -> Layout:
        """The recorded initial layout (objects, first arm configuration, gripper command)."""
        start = self.metadata["initial_layout"]
        return Layout(
            objects=start["objects"],
            arm_q=start["arm_q"],
            gripper_command=start["gripper_command"],
            seed=tuple(self.metadata["seed"]),
        )


def read_episode_metadata(dataset_root: str | Path) -> dict[int, dict[str, Any]]:
    """episode_index -> {"trial", "seed", "initial_layout"} from a LeRobot dataset's
    meta/episodes (merged datasets included); empty for a dataset written without them."""
    import pandas as pd

    out: dict[int, dict[str, Any]] = {}
    for path in sorted((Path(dataset_root) / "meta" / "episodes").rglob("*.parquet")):
        df = pd.read_parquet(path)
        if not set(EPISODE_METADATA_COLUMNS.values()) <= set(df.columns):
            continue
        for _, row in df.iterrows():
            out[int(row["episode_index"])] = {
                k: json.loads(row[c]) for k, c in EPISODE_METADATA_COLUMNS.items()
            }
    return out


def read_recorded_episodes(
    dataset_root: str | Path, episodes: list[int] | None = None
) -> list[RecordedEpisode]:
    """The recorded rows of `episodes` (default all) of a LeRobot dataset, from its data
    parquet files (no video decoding). Raises ValueError for a dataset without DREAM's
    episode metadata (nothing to replay from)."""
    import pandas as pd

    root = Path(dataset_root)
    metadata = read_episode_metadata(root)
    if not metadata:
        raise ValueError(f"{root}: no episode metadata (initial layouts) to replay from")
    wanted = sorted(metadata) if episodes is None else list(episodes)
    frames = pd.concat(
        [pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))],
        ignore_index=True,
    ).sort_values("index")
    out = []
    for e in wanted:
        rows = frames[frames["episode_index"] == e].sort_values("frame_index")
        env = np.stack(rows[ENVIRONMENT_STATE].to_numpy()) if ENVIRONMENT_STATE in rows else None
        out.append(
            RecordedEpisode(
                e,
                np.stack(rows[ACTION].to_numpy()).astype(np.float32),
                np.stack(rows[STATE].to_numpy()).astype(np.float32),
                None if env is None else env.astype(np.float32),
                metadata[e],
            )
        )
    return out


class ReplayPolicy:
    """Plays an episode's recorded actions in order (a lerobot-style select_action) and
    records how far each observation's arm joints are from the recorded observation.state
    of the same frame (max_state_error_rad)."""

    def __init__(self, episode: RecordedEpisode) -> None:
        self.episode = episode
        self.reset()

    def reset(self) -> None:
        self.step = 0
        self.max_state_error_rad = 0.0

    def select_action(self, observation: dict[str, Any]) -> torch.Tensor:
        ep = self.episode
        i = min(self.step, len(ep.actions) - 1)
        seen = observation[STATE][0].numpy()
        n_arm = len(seen) - 1  # the last state entry is the gripper opening
        error = float(np.max(np.abs(seen[:n_arm] - ep.states[i, :n_arm])))
        self.max_state_error_rad = max(self.max_state_error_rad, error)
        self.step += 1
        return torch.from_numpy(ep.actions[i].copy())[None]

    @property
    def steps(self) -> int:
        """Control steps of a replay: T frames need T - 1 actions (the last row is the end)."""
        return len(self.episode.actions) - 1


@dataclass(frozen=True)
class ReplayGate:
    """The replay gate: success rate of the replayed episodes (rubric passed and the arm
    within state_tolerance_rad of the recording at every frame) against the threshold,
    with a message a user can act on and the evaluation behind it."""

    value: float
    threshold: float
    episodes: list[int]
    report: EvaluationReport
    drift_rad: dict[int, float] = field(default_factory=dict)
    state_tolerance_rad: float = STATE_TOLERANCE_RAD

    @property
    def passed(self) -> bool:
        return self.value >= self.threshold

    @property
    def message(self) -> str:
        n = len(self.episodes)
        if self.passed:
            return f"replay success {self.value:.2f} >= {self.threshold:.2f} over {n} episodes"
        bad = [e.to_json() for e in self.report.episodes if not e.success]
        why = "; ".join(
            f"episode {self.episodes[b['index']]}: "
            + (b["reason"] if b["failed_stage"] else "replayed state drifted from the recording")
            + f" (drift {self.drift_rad[self.episodes[b['index']]]:.3f} rad)"
            for b in bad[:3]
        )
        return (
            f"replay success {self.value:.2f} < {self.threshold:.2f} over {n} episodes: the "
            f"dataset's actions do not reproduce its observations ({why}); an action row "
            "off by a frame from its observation does this"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "name": "replay",
            "value": self.value,
            "threshold": self.threshold,
            "passed": self.passed,
            "message": self.message,
            "episodes": self.episodes,
            "state_tolerance_rad": self.state_tolerance_rad,
            "max_drift_rad": {str(k): round(v, 5) for k, v in self.drift_rad.items()},
            "wilson_interval": [round(v, 4) for v in self.report.interval],
            "failures_by_stage": self.report.failures_by_stage,
            "machine_s": round(self.report.machine_s, 3),
        }


def sample_episodes(total: int, k: int) -> list[int]:
    """k episode indices spread evenly over [0, total) (all of them when k >= total)."""
    if k >= total:
        return list(range(total))
    return sorted({int(v) for v in np.rint(np.linspace(0, total - 1, k))})


def replay_gate(
    twin: Twin,
    dataset_root: str | Path,
    *,
    sample: int = 5,
    threshold: float = REPLAY_THRESHOLD,
    state_tolerance_rad: float = STATE_TOLERANCE_RAD,
    episodes: list[int] | None = None,
) -> ReplayGate:
    """Replay `episodes` (default `sample` spread over the dataset) through the closed-loop
    evaluator and score them: an episode passes when the rubric passes and the replayed arm
    stays within state_tolerance_rad of the recorded observation.state."""
    root = Path(dataset_root)
    if episodes is None:
        total = json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
        episodes = sample_episodes(int(total), sample)
    recorded = read_recorded_episodes(root, episodes)
    loop = ClosedLoop(twin)
    results: list[EpisodeResult] = []
    drift: dict[int, float] = {}
    passed = 0
    for i, ep in enumerate(recorded):
        policy = ReplayPolicy(ep)
        result = loop.rollout(policy, ep.layout, max_steps=policy.steps, index=i)
        results.append(result)
        drift[ep.index] = policy.max_state_error_rad
        passed += result.success and policy.max_state_error_rad <= state_tolerance_rad
    report = EvaluationReport(results)
    value = passed / len(recorded) if recorded else 0.0
    return ReplayGate(value, threshold, list(episodes), report, drift, state_tolerance_rad)


__all__ = [
    "REPLAY_THRESHOLD",
    "STATE_TOLERANCE_RAD",
    "RecordedEpisode",
    "ReplayGate",
    "ReplayPolicy",
    "read_episode_metadata",
    "read_recorded_episodes",
    "replay_gate",
    "sample_episodes",
]
