"""Manifest -> scene description: composition (compose.py), geometric validation
(validate.py) and the pybullet bodies both the validator and the simulators build (bodies.py)."""

from services.scene.compose import compose_manifest_file, compose_scene, derive_support
from services.scene.validate import validate_scene

__all__ = ["compose_manifest_file", "compose_scene", "derive_support", "validate_scene"]
