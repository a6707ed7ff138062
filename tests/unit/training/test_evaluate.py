"""The closed-loop evaluator (services/training/evaluate.py): Wilson intervals, held-out layouts
(seeded, in the scene's regions, disjoint from training seeds), a checkpoint whose features are
not the job's is refused naming both lists, and an untrained lerobot ACT policy built from a
generated dataset's features runs end to end on two held-out layouts (report and videos)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.dataset_format import ENVIRONMENT_STATE, FRONT_IMAGE, STATE, WRIST_IMAGE
from services.training.evaluate import (
    EVALUATION_SALT,
    FeatureMismatch,
    LerobotPolicy,
    check_policy_features,
    evaluate_policy,
    held_out_layouts,
    wilson_interval,
)
from services.training.replay import read_episode_metadata
from tests.factories.twin import example, make_twin, twin_dataset

pytestmark = pytest.mark.timeout(1200)  # the shared twin dataset: planned and rendered once


@pytest.fixture(scope="module")
def dataset():
    return twin_dataset()


def test_wilson_interval_matches_the_closed_form():
    lo, hi = wilson_interval(5, 10)
    assert math.isclose(lo, 0.2366, abs_tol=1e-4) and math.isclose(hi, 0.7634, abs_tol=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.2775, abs_tol=1e-4)
    assert wilson_interval(10, 10)[1] == 1.0 and wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_held_out_layouts_are_seeded_in_region_and_skip_training_seeds():
    _, scene, _ = example()
    first = held_out_layouts(scene, 3, seed=4)
    again = held_out_layouts(scene, 3, seed=4)
    assert [lay.to_json() for lay in first] == [lay.to_json() for lay in again]
    assert [lay.seed for lay in first] == [(4, EVALUATION_SALT, i) for i in range(3)]
    skipping = held_out_layouts(scene, 2, seed=4, exclude=[[4, EVALUATION_SALT, 0]])
    assert [lay.seed for lay in skipping] == [(4, EVALUATION_SALT, 1), (4, EVALUATION_SALT, 2)]
    np.testing.assert_allclose(skipping[0].objects["blue_block"], first[1].objects["blue_block"])
    for layout in first:
        for obj in scene.objects:
            x, y = layout.objects[obj.name][:2]
            assert obj.region.x[0] - 0.01 <= x <= obj.region.x[1] + 0.01
            assert obj.region.y[0] - 0.01 <= y <= obj.region.y[1] + 0.01
    assert len({tuple(np.round(lay.objects["blue_block"][:2], 4)) for lay in first}) == 3


def test_a_checkpoint_with_other_features_is_refused_naming_both(dataset):
    twin = make_twin(dataset)
    wrong = {FRONT_IMAGE: (3, 48, 64), WRIST_IMAGE: (3, 24, 32), STATE: (8,)}
    with pytest.raises(FeatureMismatch) as info:
        check_policy_features(wrong, twin)
    text = str(info.value)
    assert "(3, 48, 64)" in text and "(3, 24, 32)" in text and ENVIRONMENT_STATE in text
    check_policy_features(twin.input_features, twin)  # the job's own: no error


def test_an_untrained_act_policy_runs_on_two_held_out_layouts(dataset, tmp_path):
    import torch
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    twin = make_twin(dataset)
    meta = LeRobotDatasetMetadata("dream/twin", root=dataset)
    features = dataset_to_policy_features(meta.features)
    config = ACTConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        device="cpu",
        pretrained_backbone_weights=None,
        chunk_size=5,
        n_action_steps=5,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        latent_dim=8,
    )
    torch.manual_seed(0)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    policy = LerobotPolicy(ACTPolicy(config), pre, post)
    _, scene, _ = example()
    trained_on = [m["seed"] for m in read_episode_metadata(dataset).values()]
    layouts = held_out_layouts(scene, 2, seed=0, exclude=trained_on)
    assert not {lay.seed for lay in layouts} & {tuple(s) for s in trained_on}
    runs = [
        evaluate_policy(
            twin,
            policy,
            layouts,
            max_steps=6,
            video_dir=tmp_path / str(k),
            seed=3,
            policy_features=policy.input_features,
        )
        for k in range(2)
    ]
    report = runs[0].to_json()
    assert report["episodes"] == 2 and report["control_steps"] == 12
    assert 0.0 <= report["success_rate"] <= 1.0
    lo, hi = report["wilson_interval"]
    assert 0.0 <= lo <= report["success_rate"] <= hi <= 1.0
    assert sum(report["failures_by_stage"].values()) == 2 - report["successes"]
    assert report["machine_s"] > 0
    for k in range(2):
        assert sorted(p.name for p in (tmp_path / str(k)).iterdir()) == [
            "episode_000.mp4",
            "episode_001.mp4",
        ]
    # Deterministic given (checkpoint, seed): the same verdicts, stage by stage.
    assert [e.verdict for e in runs[0].episodes] == [e.verdict for e in runs[1].episodes]
