"""Fine-tuning policies on DREAM datasets with lerobot: which datasets may be merged
(`check_compatible`), merging them (`merge_datasets`), the `lerobot-train` subprocess with its
metrics parsed as it trains (`run_trainer`), and the checkpoints it leaves (`find_checkpoints`)."""

from services.training.datasets import (
    DatasetInfo,
    IncompatibleDatasets,
    check_compatible,
    dataset_info,
    merge_datasets,
    read_dataset_info,
)
from services.training.trainer import (
    POLICIES,
    Checkpoint,
    MissingWeights,
    StepMetrics,
    TrainerResult,
    TrainSpec,
    find_checkpoints,
    parse_step_line,
    resolve_device,
    run_trainer,
    trainer_command,
)

__all__ = [
    "POLICIES",
    "Checkpoint",
    "DatasetInfo",
    "IncompatibleDatasets",
    "MissingWeights",
    "StepMetrics",
    "TrainSpec",
    "TrainerResult",
    "check_compatible",
    "dataset_info",
    "find_checkpoints",
    "merge_datasets",
    "parse_step_line",
    "read_dataset_info",
    "resolve_device",
    "run_trainer",
    "trainer_command",
]
