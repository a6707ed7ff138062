"""Unit tests of the workspace manifest (services/core/manifest.py): the demo manifest parses,
each kind of mistake is reported with its path, and the published JSON Schema."""

from __future__ import annotations

import json
from collections.abc import Callable

import pytest

from services.core.errors import InvalidInput, ManifestError
from services.core.manifest import (
    FrameSamplingParams,
    manifest_json_schema,
    parse_manifest,
)
from tests.factories.manifest import DEMO_MANIFEST, make_manifest


def test_demo_manifest_is_valid():
    manifest = parse_manifest(DEMO_MANIFEST.read_bytes())
    assert manifest.robot.name == "xarm7"
    assert len(manifest.robot.capture_joint_positions) == 7
    assert [o.name for o in manifest.objects] == ["blue_block", "red_bowl"]
    assert manifest.objects[1].movable is False
    assert manifest.objects[0].initial_pose.orientation_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert manifest.cameras.wrist is not None
    assert manifest.generation.source_demos == 4
    assert manifest.generation.ingest == FrameSamplingParams(frame_count=24)
    assert manifest.generation.until is None
    assert manifest.human_time.capture_s is None


def test_text_bytes_and_dict_parse_the_same():
    data = make_manifest()
    text = json.dumps(data)
    assert parse_manifest(text) == parse_manifest(text.encode()) == parse_manifest(data)


def test_dump_parses_back_to_the_same_manifest():
    manifest = parse_manifest(make_manifest(until="taskspec"))
    assert parse_manifest(manifest.model_dump(mode="json")) == manifest


def _set(path: str, value) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        *parents, last = path.split(".")
        target = data
        for p in parents:
            target = target[int(p)] if isinstance(target, list) else target[p]
        if isinstance(target, list):
            target[int(last)] = value
        else:
            target[last] = value
    return mutate


def _duplicate_first_object(data: dict) -> None:
    data["objects"].append(dict(data["objects"][0]))


BAD_MANIFESTS = [
    ("non-unit quaternion",
     _set("cameras.fixed.extrinsics.orientation_wxyz", [1.0, 1.0, 0.0, 0.0]),
     "cameras.fixed.extrinsics.orientation_wxyz", "unit norm (got 1.4142)"),
    ("reversed region",
     _set("randomisation.region.x", [0.6, 0.35]),
     "randomisation.region", "x range is reversed (0.6 > 0.35)"),
    ("reversed yaw",
     _set("randomisation.region.yaw", [1.0, -1.0]),
     "randomisation.region", "yaw range is reversed"),
    ("unknown object in per_object",
     _set("randomisation.per_object", {"ghost": {"x": [0, 1], "y": [0, 1]}}),
     "$", "randomisation names unknown objects: ghost"),
    ("duplicate object names", _duplicate_first_object,
     "$", "object names must be unique, repeated: blue_block"),
    ("wrong joint count for xarm7",
     _set("robot.capture_joint_positions", [0.0] * 6),
     "robot", "xarm7 has 7 arm joints, got 6 joint positions"),
    ("frame_count too small", _set("generation.ingest.frame_count", 1),
     "generation.ingest", "frame_count must be between 2 and 2000"),
    ("frame_count too large", _set("generation.ingest.frame_count", 2001),
     "generation.ingest", "frame_count must be between 2 and 2000"),
    ("unknown top-level key", _set("colour", "blue"),
     "colour", "Extra inputs are not permitted"),
    ("unknown nested key", _set("robot.gripper", "parallel"),
     "robot.gripper", "Extra inputs are not permitted"),
    ("blank instruction", _set("instruction", "   "),
     "$", "instruction is blank"),
    ("wrong version", _set("version", "2"), "version", "'1'"),
    ("unknown until stage", _set("generation.until", "deploy"), "generation.until", "ingest"),
    ("negative focal length", _set("cameras.fixed.intrinsics.fx", -1.0),
     "cameras.fixed.intrinsics.fx", "greater than 0"),
    ("zero object size", _set("objects.0.size_m", [0.04, 0.0, 0.04]),
     "objects.0.size_m.1", "greater than 0"),
    ("negative declared time", _set("human_time.calibration_s", -5),
     "human_time.calibration_s", "greater than or equal to 0"),
    ("unknown video codec", _set("generation.video_codec", "mjpeg"),
     "generation.video_codec", "'h264'"),
]


@pytest.mark.parametrize(("mutate", "path", "message"),
                         [case[1:] for case in BAD_MANIFESTS],
                         ids=[case[0] for case in BAD_MANIFESTS])
def test_bad_manifest_reports_path_and_reason(mutate, path, message):
    data = make_manifest()
    mutate(data)
    with pytest.raises(ManifestError) as info:
        parse_manifest(data)
    err = info.value
    assert isinstance(err, InvalidInput)
    matching = [e for e in err.errors if e["path"] == path]
    assert matching, err.errors
    assert any(message in e["message"] for e in matching), matching
    assert err.message.startswith("manifest is invalid: ")


def test_missing_required_fields_are_each_reported():
    data = make_manifest()
    del data["robot"], data["instruction"]
    with pytest.raises(ManifestError) as info:
        parse_manifest(data)
    assert {e["path"] for e in info.value.errors} == {"robot", "instruction"}


def test_malformed_json_text_is_a_manifest_error():
    with pytest.raises(ManifestError) as info:
        parse_manifest('{"robot": ')
    assert [e["path"] for e in info.value.errors] == ["$"]


def test_unregistered_robot_joint_count_is_not_checked_here():
    data = make_manifest()
    data["robot"] = {"name": "my_arm", "capture_joint_positions": [0.1, 0.2, 0.3]}
    assert parse_manifest(data).robot.capture_joint_positions == [0.1, 0.2, 0.3]


def test_json_schema_describes_the_top_level():
    schema = manifest_json_schema()
    assert schema["type"] == "object"
    assert schema["additionalProperties"] is False
    assert set(schema["properties"]) == {
        "version", "robot", "cameras", "objects", "randomisation", "instruction",
        "human_time", "generation", "labels"}
    assert set(schema["required"]) == {"robot", "cameras", "instruction"}
    assert {"Pose", "Robot", "Region", "Generation"} <= set(schema["$defs"])
    json.dumps(schema)  # serialisable as published


# --- hostile numbers and asset paths (issue 18, items 5 and 6) ---------------------------------

NAN, INF = float("nan"), float("inf")

NON_FINITE = [
    "robot.capture_joint_positions.3",
    "robot.base_pose.position.0",
    "cameras.fixed.intrinsics.fx",
    "cameras.fixed.intrinsics.cx",
    "cameras.fixed.extrinsics.position.2",
    "cameras.fixed.extrinsics.orientation_wxyz.1",
    "cameras.wrist.hand_eye.orientation_wxyz.0",
    "objects.0.size_m.1",
    "objects.0.initial_pose.position.0",
    "randomisation.region.x.1",
    "randomisation.region.yaw.0",
    "human_time.calibration_s",
    "human_time.capture_s",
    "human_time.task_specification_s",
    "generation.ingest.blur_ratio",
]


def _with(path: str, value) -> dict:
    data = make_manifest()
    data.setdefault("robot", {}).setdefault("base_pose", {"position": [0.0, 0.0, 0.0]})
    _set(path, value)(data)
    return data


@pytest.mark.parametrize("value", [NAN, INF, -INF], ids=["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("path", NON_FINITE)
def test_non_finite_numbers_are_refused_with_their_path(path, value):
    data = _with(path, value)
    for form in (data, json.dumps(data)):  # the API parses text: NaN / Infinity tokens
        with pytest.raises(ManifestError) as info:
            parse_manifest(form)
        assert path in {e["path"] for e in info.value.errors}, info.value.errors


def test_non_finite_float_fields_name_the_exact_path():
    text = json.dumps(_with("human_time.calibration_s", INF))
    assert '"calibration_s": Infinity' in text
    with pytest.raises(ManifestError) as info:
        parse_manifest(text)
    assert info.value.errors == [
        {"path": "human_time.calibration_s", "message": "Input should be a finite number"}
    ]


def test_an_overflowing_literal_is_infinite_and_refused():
    text = json.dumps(make_manifest()).replace('"calibration_s": 120', '"calibration_s": 1e400')
    with pytest.raises(ManifestError) as info:
        parse_manifest(text)
    assert [e["path"] for e in info.value.errors] == ["human_time.calibration_s"]


def test_a_nan_quaternion_fails_the_unit_norm_check_too():
    from services.core.manifest import Pose

    # Bypass the finite-number check: the norm check alone must refuse a NaN norm.
    with pytest.raises(ValueError, match="unit norm"):
        Pose._unit_quaternion((NAN, 0.0, 0.0, 0.0))
    with pytest.raises(ManifestError) as info:
        parse_manifest(_with("objects.0.initial_pose.orientation_wxyz", [NAN, 0.0, 0.0, 0.0]))
    assert [e["path"] for e in info.value.errors] == ["objects.0.initial_pose.orientation_wxyz.0"]


@pytest.mark.parametrize("value", [NAN, INF, "NaN"], ids=["NaN", "Infinity", "string"])
@pytest.mark.parametrize("field", ["target_demos", "source_demos", "seed", "fps",
                                   "augment_trials_per_shard"])  # fmt: skip
def test_non_finite_generation_numbers_are_refused(field, value):
    with pytest.raises(ManifestError) as info:
        parse_manifest(json.dumps(make_manifest(**{field: value})))
    assert f"generation.{field}" in {e["path"] for e in info.value.errors}


LIBRARY = ["block", "red_bowl", "mug"]


@pytest.mark.parametrize("asset", [
    "/etc/passwd", "../../secrets/key.obj", "meshes/cup.stl", "C:\\meshes\\cup.ply",
    "cup.obj", "CUP.STL", "scan.glb", "scan.gltf", "scan.dae", "scan.off", "cloud.ply",
])  # fmt: skip
def test_api_manifests_refuse_asset_paths(asset):
    data = make_manifest()
    data["objects"][1]["asset"] = asset
    with pytest.raises(ManifestError) as info:
        parse_manifest(json.dumps(data), library_assets=LIBRARY)
    [err] = info.value.errors
    assert err["path"] == "objects.1.asset"
    assert "file path" in err["message"] and "block, mug, red_bowl" in err["message"]


def test_api_manifests_refuse_unknown_assets_and_name_the_library():
    data = make_manifest()
    data["objects"][0]["asset"] = "dragon"
    with pytest.raises(ManifestError) as info:
        parse_manifest(data, library_assets=LIBRARY)
    assert info.value.errors == [
        {"path": "objects.0.asset",
         "message": "Value error, unknown asset 'dragon'; known: block, mug, red_bowl"}
    ]  # fmt: skip


def test_library_assets_pass_and_the_cli_keeps_mesh_paths():
    assert parse_manifest(make_manifest(), library_assets=LIBRARY).objects[0].asset == "block"
    data = make_manifest()
    data["objects"][0]["asset"] = "meshes/my_part.obj"
    assert parse_manifest(data).objects[0].asset == "meshes/my_part.obj"  # embedded CLI
