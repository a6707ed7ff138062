"""services/training/trainer.py: the run parameters are checked, the lerobot-train command
(fresh and resumed), its log lines parsed into exact steps, checkpoints counted only once
lerobot has finished writing them, and weights that are not on the machine refused."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from services.core.errors import InvalidInput
from services.training import (
    MissingWeights,
    TrainSpec,
    find_checkpoints,
    parse_step_line,
    trainer_command,
)
from services.training.trainer import check_weights_available


def test_spec_refuses_bad_values_with_paths():
    with pytest.raises(InvalidInput) as err:
        TrainSpec(policy="pi0", steps=0, device="tpu", policy_options={"device": "cpu", "x y": 1})
    paths = {e["path"] for e in err.value.errors}
    assert paths == {"policy", "steps", "device", "policy_options.device", "policy_options.x y"}
    with pytest.raises(InvalidInput, match="plain word"):
        TrainSpec(policy_options={"vision_backbone": "resnet18 --output_dir=/etc"})


def test_fresh_and_resumed_commands(tmp_path):
    spec = TrainSpec(policy="act", steps=4, batch_size=2, seed=7, save_freq=2,
                     policy_options={"chunk_size": 4, "use_vae": False})
    cmd = trainer_command(spec, dataset_root=tmp_path / "d", repo_id="dream/x",
                          output_dir=tmp_path / "o", device="cpu")
    assert cmd[1:3] == ["-m", "services.training.lerobot_entry"]
    for arg in ("--policy.type=act", "--policy.device=cpu", "--steps=4", "--batch_size=2",
                "--seed=7", "--save_freq=2", "--policy.chunk_size=4", "--policy.use_vae=false",
                "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
                f"--dataset.root={tmp_path / 'd'}", "--dataset.repo_id=dream/x"):
        assert arg in cmd
    resumed = trainer_command(spec, dataset_root=tmp_path / "d", repo_id="dream/x",
                              output_dir=tmp_path / "o", device="cpu",
                              resume_from=tmp_path / "o/checkpoints/000002")
    assert "--resume=true" in resumed
    assert f"--config_path={tmp_path}/o/checkpoints/000002/pretrained_model/train_config.json" \
        in resumed
    assert not any(a.startswith("--policy.") for a in resumed)  # the checkpoint's config


def test_step_lines_parse_exactly():
    line = ("Training:  50%|#####     | 2/4 [00:10<00:10, 5.32s/step]INFO 2026-12-17 06:45:33 "
            "ot_train.py:435 step:1500 smpl:3000 ep:1 epch:0.33 loss:0.529 grdn:42.049 "
            "lr:1.0e-05 updt_s:5.102 data_s:0.020")
    m = parse_step_line(line)
    assert (m.step, m.loss, m.lr) == (1500, 0.529, 1e-05)
    assert m.extra == {"grdn": 42.049, "updt_s": 5.102, "data_s": 0.02}
    assert parse_step_line("INFO ot_train.py:455 Checkpoint policy after step 2") is None
    assert parse_step_line("step:2K smpl:4K ep:1 epch:0.3 loss:0.5 lr:1e-5") is None


def _checkpoint(root: Path, step: int) -> None:
    d = root / "checkpoints" / f"{step:06d}"
    (d / "pretrained_model").mkdir(parents=True)
    (d / "training_state").mkdir()
    (d / "pretrained_model" / "model.safetensors").write_bytes(b"x")
    (d / "training_state" / "training_step.json").write_text(f'{{"step": {step}}}')


def test_checkpoints_count_once_last_points_at_them(tmp_path):
    assert find_checkpoints(tmp_path) == []
    _checkpoint(tmp_path, 2)
    assert find_checkpoints(tmp_path) == []  # being written: `last` not moved yet
    os.symlink("000002", tmp_path / "checkpoints" / "last")
    _checkpoint(tmp_path, 4)
    assert [c.step for c in find_checkpoints(tmp_path)] == [2]
    assert [c.step for c in find_checkpoints(tmp_path, finished=True)] == [2, 4]
    (tmp_path / "checkpoints" / "000006").mkdir()  # an empty folder is no checkpoint
    assert [c.step for c in find_checkpoints(tmp_path, finished=True)] == [2, 4]


def test_weights_not_on_the_machine_fail_with_the_reason(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    check_weights_available(TrainSpec())  # from scratch by default: nothing needed
    weights = {"pretrained_backbone_weights": "ResNet18_Weights.IMAGENET1K_V1"}
    spec = TrainSpec(policy_options=weights)
    with pytest.raises(MissingWeights, match=r"not on this machine.*resnet18-f37072fd\.pth"):
        check_weights_available(spec)
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    (tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth").write_bytes(b"w")
    check_weights_available(spec)
