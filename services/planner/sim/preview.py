"""The fixed camera's view of a scene, rendered by the pybullet world (TinyRenderer): what
`dream scene compose` shows a user before they film."""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from services.core.scene import SceneDescription
from services.planner.sim.world import World
from services.scene import compose_manifest_file, validate_scene


def render_preview(scene: SceneDescription, png_path: str | Path, *, joint_positions=None) -> Path:
    """PNG of the scene seen by the fixed camera (exact intrinsics and extrinsics, pybullet
    TinyRenderer), the arm at `joint_positions` (default the capture joints)."""
    png_path = Path(png_path)
    with World(scene, visuals=True) as world:
        world.set_arm(
            scene.robot.capture_joint_positions if joint_positions is None else joint_positions
        )
        image = world.render_camera(scene.cameras.fixed.intrinsics, scene.cameras.fixed.extrinsics)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image.rgb).save(png_path)
    return png_path


def write_scene_preview(manifest_path: str | Path, out_dir: str | Path) -> tuple[Path, Path]:
    """Compose and validate a manifest file's scene, write OUT/scene.json and OUT/preview.png
    and return their paths. Raises InvalidInput when the scene is invalid."""
    scene = compose_manifest_file(manifest_path)
    validate_scene(scene)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene_path = out / "scene.json"
    scene_path.write_text(scene.model_dump_json(indent=2) + "\n")
    return scene_path, render_preview(scene, out / "preview.png")
