"""Issue 16's acceptance sweep as a test: each priority case of bench/fidelity.py (variant x
{textured, plain} x {xArm7, Panda}, seed 0) through the bench's own case runner (capture
generator, ingest sampling, pycolmap SfM, alignment with both stills and with none), judged by
the bench's acceptance_violations: anchored estimate within 5 mm / 0.5 deg / 0.5 %, a textured
arm's robot-appearance estimate within 3 mm / 0.3 deg / 0.3 %, a plain arm without stills
within 5 mm / 0.5 deg / 0.5 % or refused by a named gate. 2-8 min per case on 2 cores
(640x480): slow."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")
pytest.importorskip("open3d")

from bench.fidelity import PRIORITY, acceptance_violations, build_parser, swept_case

pytestmark = [pytest.mark.slow, pytest.mark.e2e, pytest.mark.timeout(2400)]

SEEDS = (0,)
CASES = [
    pytest.param(variant, robot, skin, seed, id=f"{variant}-{robot}-{skin}-s{seed}")
    for variant in PRIORITY
    for seed in SEEDS
    for robot in ("xarm7", "panda")
    for skin in ("textured", "plain")
]


@pytest.mark.parametrize(("variant", "robot", "skin", "seed"), CASES)
def test_a_swept_case_meets_the_acceptance(
    variant: str, robot: str, skin: str, seed: int, tmp_path: Path
):
    # The bench's defaults: block_into_bowl, 48 of 120 frames at 640x480, no --weak-wrist.
    case = swept_case(robot, skin, variant, seed, build_parser().parse_args([]), tmp_path)
    result = case["result"]
    print(f"\n{variant} {robot} {skin} s{seed}: outcomes {result.get('outcomes')}; "
          f"no stills: {(result.get('alignment') or {}).get('no_stills_reason')}")  # fmt: skip
    assert acceptance_violations(case) == []
