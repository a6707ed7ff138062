"""lerobot's trainer as a subprocess: the command for a run (or its resume from a checkpoint),
the step/loss/learning-rate lines it prints parsed as they come, cancellation (the process is
terminated, then killed), and the checkpoints it has finished writing."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from services.core.errors import InvalidInput, StageError

Device = Literal["auto", "cpu", "cuda"]

# Policies lerobot trains offline from a DREAM dataset. Their vision backbones start from
# scratch unless policy_options name torchvision weights, which must already be on the machine.
POLICIES: dict[str, dict[str, Any]] = {
    "act": {"pretrained_backbone_weights": None},
    "diffusion": {"pretrained_backbone_weights": None},
}
# torchvision weight names -> the file torch.hub caches them as.
_KNOWN_WEIGHTS = {
    "ResNet18_Weights.IMAGENET1K_V1": "resnet18-f37072fd.pth",
    "ResNet34_Weights.IMAGENET1K_V1": "resnet34-b627a593.pth",
    "ResNet50_Weights.IMAGENET1K_V1": "resnet50-0676ba61.pth",
    "ResNet50_Weights.IMAGENET1K_V2": "resnet50-11ad3fa6.pth",
}
_OPTION_NAME = re.compile(r"^[a-z][a-z0-9_]*(\.[a-z][a-z0-9_]*)*$")
_RESERVED = {"type", "device", "push_to_hub", "repo_id", "pretrained_path"}


class MissingWeights(StageError):
    """The policy needs pretrained weights that are not on this machine (nothing is
    downloaded)."""


@dataclass(frozen=True)
class TrainSpec:
    """A fine-tune run's training parameters. `policy_options` are lerobot policy fields
    (`dim_model`, `chunk_size`, ...) passed as --policy.NAME=VALUE; `save_freq` is in steps."""

    policy: str = "act"
    steps: int = 2000
    batch_size: int = 8
    seed: int = 0
    device: Device = "auto"
    save_freq: int = 500
    log_freq: int = 1
    policy_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        errors = []
        if self.policy not in POLICIES:
            errors.append(("policy", f"unknown policy {self.policy!r}; one of {sorted(POLICIES)}"))
        for name, value, low in (
            ("steps", self.steps, 1),
            ("batch_size", self.batch_size, 1),
            ("save_freq", self.save_freq, 1),
            ("log_freq", self.log_freq, 1),
            ("seed", self.seed, 0),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                errors.append((name, f"must be an integer >= {low}, got {value!r}"))
        if self.device not in ("auto", "cpu", "cuda"):
            errors.append(("device", f"must be auto, cpu or cuda, got {self.device!r}"))
        for name, value in self.policy_options.items():
            if not _OPTION_NAME.match(str(name)) or name in _RESERVED:
                errors.append((f"policy_options.{name}", "not a policy option that may be set"))
            elif not (value is None or isinstance(value, bool | int | float | str)):
                errors.append((f"policy_options.{name}", "must be a number, string or null"))
            elif isinstance(value, str) and not re.fullmatch(r"[\w.\-]+", value):
                errors.append((f"policy_options.{name}", "must be a plain word"))
        if errors:
            raise InvalidInput(
                "; ".join(f"{path}: {msg}" for path, msg in errors),
                errors=[{"path": path, "message": msg} for path, msg in errors],
            )

    def policy_fields(self) -> dict[str, Any]:
        return {**POLICIES[self.policy], **self.policy_options}


def _torch_hub_checkpoints() -> Path:
    """torch.hub's weights folder, found the way torch finds it (without importing torch)."""
    home = os.environ.get("TORCH_HOME") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "torch"
    )
    return Path(home) / "hub" / "checkpoints"


def check_weights_available(spec: TrainSpec) -> None:
    """Raises MissingWeights when the policy's backbone weights are not on this machine."""
    weights = spec.policy_fields().get("pretrained_backbone_weights")
    if weights is None:
        return
    filename = _KNOWN_WEIGHTS.get(str(weights))
    where = _torch_hub_checkpoints()
    if filename is None or not (where / filename).is_file():
        raise MissingWeights(
            f"policy {spec.policy} needs pretrained weights {weights} that are not on this "
            f"machine ({where / (filename or '?')}); nothing is downloaded: put the file there "
            "or set policy_options.pretrained_backbone_weights to null"
        )


def resolve_device(device: Device) -> str:
    """`auto` is cuda when this machine has a CUDA device, else cpu."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _value(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def trainer_command(
    spec: TrainSpec,
    *,
    dataset_root: Path,
    repo_id: str,
    output_dir: Path,
    device: str,
    resume_from: Path | None = None,
) -> list[str]:
    """The lerobot-train command line. With `resume_from` (a checkpoint folder holding
    pretrained_model/ and training_state/), lerobot resumes it: the step counter, optimizer
    and RNG states continue from there, into `output_dir`."""
    command = [sys.executable, "-m", "services.training.lerobot_entry"]
    common = [
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={spec.steps}",
        f"--save_freq={spec.save_freq}",
        f"--log_freq={spec.log_freq}",
    ]
    if resume_from is not None:
        config = Path(resume_from) / "pretrained_model" / "train_config.json"
        return [*command, f"--config_path={config}", "--resume=true", *common]
    return [
        *command,
        f"--dataset.repo_id={repo_id}",
        f"--policy.type={spec.policy}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        *[f"--policy.{k}={_value(v)}" for k, v in sorted(spec.policy_fields().items())],
        f"--batch_size={spec.batch_size}",
        f"--seed={spec.seed}",
        "--num_workers=0",
        "--wandb.enable=false",
        *common,
    ]


def trainer_env() -> dict[str, str]:
    """The trainer's environment: offline (never a hub download), this checkout importable."""
    root = str(Path(__file__).resolve().parents[2])
    path = os.environ.get("PYTHONPATH")
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "PYTHONPATH": root + (os.pathsep + path if path else ""),
        "PYTHONUNBUFFERED": "1",
    }


@dataclass(frozen=True)
class StepMetrics:
    """One logged training step: loss and learning rate as lerobot printed them (the mean over
    the steps since the previous log line), plus its other meters (grdn, updt_s, ...)."""

    step: int
    loss: float
    lr: float
    extra: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"step": self.step, "loss": self.loss, "lr": self.lr, **self.extra}


_STEP_LINE = re.compile(r"\bstep:(\d+)\s+smpl:\S+\s+ep:\S+\s+epch:\S+((?:\s+\w+:\S+)*)")
_METER = re.compile(r"(\w+):([-+0-9.eE]+|nan|inf)")


def parse_step_line(line: str) -> StepMetrics | None:
    """The metrics of a lerobot training log line (`step:12 smpl:96 ep:2 epch:0.5 loss:0.41
    grdn:3.1 lr:1.0e-05 updt_s:0.2 data_s:0.01`), or None for any other line. tqdm's progress
    bar may precede it on the same line."""
    match = _STEP_LINE.search(line)
    if match is None:
        return None
    meters = {k: float(v) for k, v in _METER.findall(match.group(2))}
    if "loss" not in meters or "lr" not in meters:
        return None
    loss, lr = meters.pop("loss"), meters.pop("lr")
    return StepMetrics(int(match.group(1)), loss, lr, meters)


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint lerobot finished writing: its step and folder (pretrained_model/ loads with
    the policy class's from_pretrained; training_state/ is what a resume needs)."""

    step: int
    path: Path


def find_checkpoints(output_dir: Path, *, finished: bool = False) -> list[Checkpoint]:
    """The complete checkpoints under output_dir/checkpoints, by step. While the trainer runs
    a checkpoint counts once `last` points at it or past it (lerobot moves `last` after writing
    one); with `finished` (the trainer exited) every checkpoint folder counts."""
    folder = Path(output_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    steps = sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and p.is_dir())
    if not finished:
        last = folder / "last"
        if not last.is_symlink() and not last.is_dir():
            return []
        target = os.path.basename(os.readlink(last)) if last.is_symlink() else ""
        if not target.isdigit():
            return []
        steps = [s for s in steps if s <= int(target)]
    out = []
    for step in steps:
        path = folder / f"{step:06d}"
        if (path / "pretrained_model" / "model.safetensors").is_file() and (
            path / "training_state" / "training_step.json"
        ).is_file():
            out.append(Checkpoint(step, path))
    return out


@dataclass(frozen=True)
class TrainerResult:
    """How the trainer ended: its exit code, whether it was stopped by a cancel, the last step
    it logged, and the tail of its output (the reason when it failed)."""

    returncode: int
    cancelled: bool
    last_step: int | None
    tail: str

    @property
    def succeeded(self) -> bool:
        return self.returncode == 0 and not self.cancelled


def _die_with_parent() -> None:
    # A worker that is SIGKILLed must not leave its trainer running (Linux: PR_SET_PDEATHSIG).
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
    except OSError:
        pass


def run_trainer(
    command: list[str],
    *,
    on_metrics: Callable[[StepMetrics], None],
    should_stop: Callable[[], bool] = lambda: False,
    on_tick: Callable[[], None] = lambda: None,
    cwd: Path | None = None,
    poll_s: float = 0.5,
    kill_after_s: float = 10.0,
    tail_lines: int = 60,
) -> TrainerResult:
    """Run the trainer to its end. Every logged step goes to `on_metrics` (from a reader
    thread); every `poll_s` `on_tick` runs (upload new checkpoints, renew a lease) and
    `should_stop` is asked: True terminates the trainer (SIGTERM, SIGKILL after
    `kill_after_s`)."""
    process = subprocess.Popen(
        command,
        cwd=cwd,
        env=trainer_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        errors="replace",
        preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
    )
    tail: deque[str] = deque(maxlen=tail_lines)
    last_step: list[int] = []

    def read() -> None:
        assert process.stdout is not None
        for raw in process.stdout:
            for line in raw.replace("\r", "\n").splitlines():
                if line.strip():
                    tail.append(line)
                metrics = parse_step_line(line)
                if metrics is not None:
                    last_step[:] = [metrics.step]
                    on_metrics(metrics)

    reader = threading.Thread(target=read, daemon=True, name="trainer-output")
    reader.start()
    cancelled = False
    try:
        while process.poll() is None:
            time.sleep(poll_s)
            on_tick()
            if not cancelled and should_stop():
                cancelled = True
                process.terminate()
                try:
                    process.wait(kill_after_s)
                except subprocess.TimeoutExpired:
                    process.kill()
    finally:
        if process.poll() is None:  # an exception in a callback: never leave it running
            process.kill()
        process.wait()
        reader.join(timeout=10)
    return TrainerResult(
        process.returncode, cancelled, last_step[0] if last_step else None, "\n".join(tail)
    )
