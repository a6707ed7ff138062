"""An object job's inputs (issue 21): the block_into_bowl workspace filmed (movable objects are
off the table while the workspace is filmed), a textured GLB cube (`object_mesh.cube`) and a
banana orbit (`object_video.banana`), and the manifest naming both as `upload:<name>`: the
cube goes into the red bowl, the banana lies beside them, so every rendered frame shows both."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "block_into_bowl"
CUBE_SIZE = (0.04, 0.04, 0.04)
# The cheapest generation that still runs every stage of an object job (embedded and Celery).
TARGET_DEMOS = 2
GENERATION = {
    "source_demos": 1,
    "target_demos": TARGET_DEMOS,
    "width": 160,
    "height": 120,
    "fps": 10,
    "splat_preset": "smoke",
    "seed": 3,
    "replay_check_episodes": 0,
}
BANANA_SEED = 101  # the orbit that passes every object gate (bench/objects.py)
BANANA_POSITION = (0.40, -0.02)  # between the cube and the bowl, in front of the fixed camera
INSTRUCTION = "put the green cube into the red bowl"


def make_textured_glb(path: Path, seed: int = 0) -> Path:
    """A cube (the manifest's size_m scales it) with a two-colour PNG texture embedded: green
    on one half of the u range, magenta on the other."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).subdivide()
    rng = np.random.default_rng(seed)
    u = box.vertices[:, 0] + 0.5
    uv = np.stack([0.05 + 0.9 * u, rng.uniform(0.1, 0.9, len(u))], axis=1)
    texture = np.zeros((16, 16, 3), dtype=np.uint8)
    texture[:, :8] = (20, 200, 40)
    texture[:, 8:] = (200, 20, 200)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    box.export(path)
    return path


@dataclass(frozen=True)
class ObjectJobInputs:
    """Local files of one object job: the workspace capture (capture.mp4, stills, manifest
    with both uploaded objects), the GLB and the banana orbit (capture.mp4, ground_truth)."""

    capture: Path
    manifest: dict
    glb: Path
    banana_video: Path
    banana_size_m: tuple[float, float, float]

    @property
    def video(self) -> Path:
        return self.capture / "capture.mp4"


def make_object_job_inputs(
    root: Path, *, frames: int = 120, orbit_s: float = 15.0, seed: int = 0, **generation
) -> ObjectJobInputs:
    """Films the workspace (`frames` at 640x480, seed) and the banana orbit (`orbit_s` seconds,
    seed 101) under root; the manifest's generation takes `generation` overrides."""
    from services.synthetic.capture import synthesize_capture
    from services.synthetic.object_capture import synthesize_object_capture

    orbit = synthesize_object_capture(
        "banana", root / "banana", seed=BANANA_SEED, duration_s=orbit_s
    )
    size = tuple(float(v) for v in json.loads(orbit.ground_truth.read_text())["size_m"])
    capture = synthesize_capture(EXAMPLE / "scene.json", root / "capture", seed=seed, frames=frames)
    manifest = json.loads(capture.manifest.read_text())
    manifest = object_job_manifest(manifest, size, **generation)
    (root / "capture" / "manifest.json").write_text(json.dumps(manifest, indent=2))
    glb = make_textured_glb(root / "cube.glb")
    return ObjectJobInputs(root / "capture", manifest, glb, orbit.video, size)  # type: ignore[arg-type]


def object_job_manifest(manifest: dict, banana_size_m, **generation) -> dict:
    """The filmed workspace's manifest with its block replaced by the uploaded cube and the
    uploaded banana (lying along y, movable, kept out of the cube's way) added."""
    data = json.loads(json.dumps(manifest))
    [block] = [o for o in data["objects"] if o["asset"] == "block"]
    block_name = block["name"]
    block.update(name="green_cube", asset="upload:cube", size_m=list(CUBE_SIZE))
    block.pop("color", None)
    block.pop("category", None)
    x, y = BANANA_POSITION
    half_turn = [0.7071068, 0.0, 0.0, 0.7071068]  # its long side along y
    data["objects"].append(
        {
            "name": "banana",
            "asset": "upload:banana",
            "size_m": [round(v, 6) for v in banana_size_m],
            "initial_pose": {
                "position": [x, y, round(banana_size_m[2] / 2, 6)],
                "orientation_wxyz": half_turn,
            },
            "movable": True,
        }
    )
    per_object = data.setdefault("randomisation", {}).setdefault("per_object", {})
    per_object["green_cube"] = per_object.pop(block_name, None) or {
        "x": [0.35, 0.55],
        "y": [0.05, 0.25],
        "yaw": [-3.14159, 3.14159],
    }
    near = {"x": [x - 0.01, x + 0.01], "y": [y - 0.01, y + 0.01], "yaw": [1.47, 1.67]}
    per_object["banana"] = near
    data["instruction"] = INSTRUCTION
    data.setdefault("generation", {}).update(generation)
    return data
