"""The Poisson visual mesh (watertight, closed at the bottom), the convex pieces in their child
process, and the gates' messages."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from services.core.errors import StageError
from services.reconstruction.objects.collision import collision_pieces
from services.reconstruction.objects.mesh import poisson_object_mesh, write_obj
from services.reconstruction.objects.params import ObjectGates
from services.reconstruction.objects.pipeline import (
    cluster_gate,
    extent_gate,
    registered_gate,
    watertight_gate,
)
from tests.unit.reconstruction.objects.conftest import box_surface_points


@pytest.fixture(scope="module")
def box_mesh():
    rng = np.random.default_rng(0)
    points = box_surface_points((0.12, 0.06, 0.05), rng, 6000)  # no bottom: it rests on z = 0
    return poisson_object_mesh(points, depth=6, max_faces=800)


def test_the_open_bottomed_box_becomes_a_watertight_mesh_of_its_volume(box_mesh):
    assert box_mesh.watertight
    assert box_mesh.vertices[:, 2].min() >= 0.0
    assert len(box_mesh.faces) <= 800
    assert box_mesh.volume_m3 == pytest.approx(0.12 * 0.06 * 0.05, rel=0.15)


def test_collision_pieces_come_back_convex_from_the_child_process(tmp_path):
    # A nearly convex shape takes convex_pieces' one-hull path: this checks the child process
    # and its files; CoACD itself costs 15-100 s on this machine and runs in bench/objects.py.
    shape = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    shape.apply_translation([0.0, 0.0, 0.03])
    path = tmp_path / "visual.obj"
    write_obj(path, shape.vertices, shape.faces)
    pieces = collision_pieces(path, tmp_path / "collision", timeout_s=280)
    assert [p.name for p in pieces] == ["piece_000.obj"]
    hull = trimesh.load(pieces[0], force="mesh")
    assert hull.is_watertight
    assert hull.volume == pytest.approx(shape.volume, rel=1e-3)


def test_a_failing_child_is_a_stage_error(tmp_path):
    (tmp_path / "broken.obj").write_text("not a mesh\n")
    with pytest.raises(StageError, match="convex decomposition failed"):
        collision_pieces(tmp_path / "broken.obj", tmp_path / "collision", timeout_s=280)


def test_gates_say_what_failed_and_what_to_film():
    gates = ObjectGates()
    assert registered_gate(gates, 30, 40).passed
    low = registered_gate(gates, 10, 40)
    assert not low.passed and "film slower" in low.message
    none = cluster_gate(gates, 12)
    assert not none.passed
    assert none.message.startswith("no object separates from the support")
    assert "film" in none.message
    cube = extent_gate(gates, (0.18, 0.17, 0.16), (0.18, 0.05, 0.03))
    assert not cube.passed and "segmentation failed" in cube.message
    assert extent_gate(gates, (0.18, 0.05, 0.031), (0.18, 0.05, 0.03)).passed


def test_the_watertight_gate_names_the_holes_and_how_to_film_them():
    assert watertight_gate(True).passed
    holes = watertight_gate(False)
    assert not holes.passed and holes.value == 0.0
    assert "not watertight" in holes.message and "film it from higher and lower" in holes.message


def test_a_banana_measured_as_a_cube_says_the_segmentation_failed():
    # size_m is a banana's, the measurement a cube's: the message says what went wrong.
    gate = extent_gate(ObjectGates(), (0.18, 0.18, 0.17), (0.18, 0.05, 0.04))
    assert not gate.passed and gate.value > 0.3
    assert "segmentation failed" in gate.message and "size_m 18.0 x 5.0 x 4.0 cm" in gate.message
