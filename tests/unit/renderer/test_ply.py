"""3DGS .ply files: exact field layout, byte-identical round trips, foreign files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.renderer import read_ply, read_ply_bytes, write_ply, write_ply_bytes
from services.renderer.ply import gaussian_ply_fields
from tests.unit.renderer.conftest import make_camera, make_scene

REFERENCE_3DGS_DEGREE3_FIELDS = (
    ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    + [f"f_rest_{i}" for i in range(45)]
    + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
)


def header_lines(blob: bytes) -> list[str]:
    return blob[: blob.index(b"end_header\n") + len(b"end_header")].decode().split("\n")


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_is_byte_identical(tmp_path, degree):
    g = make_scene(make_camera(), 50, seed=degree, sh_degree=degree)
    blob = write_ply_bytes(g)
    back = read_ply_bytes(blob)
    for a, b in zip(back.tensors(), g.tensors(), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert write_ply_bytes(back) == blob
    path = write_ply(g, tmp_path / "splat.ply")
    assert path.read_bytes() == blob
    assert write_ply_bytes(read_ply(path)) == blob


def test_header_uses_exactly_the_3dgs_names_and_layout():
    g = make_scene(make_camera(), 7, sh_degree=3)
    blob = write_ply_bytes(g)
    lines = header_lines(blob)
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 7"]
    assert lines[3:-1] == [f"property float {name}" for name in REFERENCE_3DGS_DEGREE3_FIELDS]
    assert gaussian_ply_fields(16) == REFERENCE_3DGS_DEGREE3_FIELDS
    data = np.frombuffer(blob[len("\n".join(lines)) + 1 :], dtype="<f4").reshape(7, -1)
    # f_rest is channel-major: all 15 red coefficients, then green, then blue
    np.testing.assert_array_equal(data[:, 9:24], g.sh[:, 1:, 0].numpy())
    np.testing.assert_array_equal(data[:, 24:39], g.sh[:, 1:, 1].numpy())
    np.testing.assert_array_equal(data[:, 6:9], g.sh[:, 0, :].numpy())
    np.testing.assert_array_equal(data[:, 54], g.opacity_logits.numpy())
    np.testing.assert_array_equal(data[:, 55:58], g.log_scales.numpy())
    np.testing.assert_array_equal(data[:, 58:62], g.rotations.numpy())
    assert data.shape[1] == 62 and not data[:, 3:6].any()  # normals are written as zeros


def test_reads_foreign_layouts_extra_fields_and_big_endian():
    g = make_scene(make_camera(), 9, sh_degree=1)
    names = ["opacity", "x", "y", "z", "red", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(9)]
    names += ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    values = {
        "opacity": g.opacity_logits, "x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2],
        "red": torch.zeros(9),
        **{f"f_dc_{c}": g.sh[:, 0, c] for c in range(3)},
        **{f"f_rest_{c * 3 + k}": g.sh[:, 1 + k, c] for c in range(3) for k in range(3)},
        **{f"scale_{i}": g.log_scales[:, i] for i in range(3)},
        **{f"rot_{i}": g.rotations[:, i] for i in range(4)},
    }  # fmt: skip
    types = {name: ("uchar" if name == "red" else "double") for name in names}
    dtype = np.dtype([(n, ">u1" if types[n] == "uchar" else ">f8") for n in names])
    rows = np.zeros(9, dtype=dtype)
    for n in names:
        rows[n] = values[n].numpy()
    header = "ply\nformat binary_big_endian 1.0\ncomment made by hand\nelement vertex 9\n"
    header += "".join(f"property {types[n]} {n}\n" for n in names) + "end_header\n"
    back = read_ply_bytes(header.encode() + rows.tobytes())
    for a, b in zip(back.tensors(), g.tensors(), strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize(
    "blob, message",
    [
        (b"not a ply", "not a PLY"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n", "ascii"),
        (b"ply\nformat binary_little_endian 1.0\nelement face 0\nend_header\n", "no 'vertex'"),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
            b"end_header\n\x00\x00\x80\x3f",
            "lacks 3DGS properties",
        ),
    ],
)
def test_bad_files_raise_clear_errors(blob, message):
    with pytest.raises(ValueError, match=message):
        read_ply_bytes(blob)


def test_truncated_file_raises():
    blob = write_ply_bytes(make_scene(make_camera(), 4))
    with pytest.raises(ValueError, match="truncated"):
        read_ply_bytes(blob[:-10])
