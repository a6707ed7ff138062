"""Read and write Gaussian sets in the standard 3DGS `.ply` layout (the one the reference
code and common splat viewers use), with numpy only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.renderer.gaussians import GaussianSet, sh_degree_of

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">"}


def gaussian_ply_fields(sh_coeffs: int) -> list[str]:
    """Vertex property names, in order, for K SH coefficients per channel: x y z nx ny nz
    f_dc_0..2 f_rest_0..3(K-1)-1 opacity scale_0..2 rot_0..3 (as the 3DGS code writes)."""
    rest = [f"f_rest_{i}" for i in range(3 * (sh_coeffs - 1))]
    return [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", *rest,
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
    ]  # fmt: skip


def write_ply_bytes(g: GaussianSet) -> bytes:
    """Encode a set as a binary little-endian 3DGS .ply: float32 properties, normals zero,
    f_rest channel-major (all red coefficients, then green, then blue), opacity as logit,
    scales as log, rotation wxyz as stored."""
    n, k = len(g), g.sh.shape[1]
    fields = gaussian_ply_fields(k)
    sh = g.sh.detach().cpu().double().numpy()
    columns = [
        g.means.detach().cpu().double().numpy(),
        np.zeros((n, 3)),
        sh[:, 0, :],
        sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1)),
        g.opacity_logits.detach().cpu().double().numpy()[:, None],
        g.log_scales.detach().cpu().double().numpy(),
        g.rotations.detach().cpu().double().numpy(),
    ]
    data = np.ascontiguousarray(np.concatenate(columns, axis=1), dtype="<f4")
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in fields]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + data.tobytes()


def write_ply(g: GaussianSet, path: str | Path) -> Path:
    """Write `g` to `path` (see write_ply_bytes); returns the path."""
    path = Path(path)
    path.write_bytes(write_ply_bytes(g))
    return path


def _parse_header(blob: bytes) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]], int]:
    end = blob.find(b"end_header")
    if not blob.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file: missing 'ply' magic or 'end_header'")
    body_start = blob.index(b"\n", end) + 1
    lines = blob[:end].decode("ascii", errors="replace").splitlines()
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for raw in lines[1:]:
        parts = raw.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise ValueError("PLY property before any element")
            if parts[1] == "list":
                elements[-1][2].append((parts[-1], "list"))
            else:
                if parts[1] not in _PLY_TYPES:
                    raise ValueError(f"unknown PLY property type {parts[1]!r}")
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in _FORMATS:
        raise ValueError(f"PLY format {fmt or '(missing)'} is not supported; need binary")
    return fmt, elements, body_start


def read_ply_bytes(blob: bytes) -> GaussianSet:
    """Decode a 3DGS .ply (binary, either endianness; extra properties ignored) into a
    float32 GaussianSet on the CPU. Values are kept as stored (quaternions unnormalised)."""
    fmt, elements, offset = _parse_header(blob)
    order = _FORMATS[fmt]
    for name, count, props in elements:
        if any(kind == "list" for _, kind in props):
            if name == "vertex":
                raise ValueError("PLY vertex element has list properties; not a 3DGS file")
            raise ValueError(f"PLY element {name!r} before 'vertex' has list properties")
        dtype = np.dtype([(p, order + kind) for p, kind in props])
        if name == "vertex":
            if len(blob) < offset + count * dtype.itemsize:
                raise ValueError("PLY file is truncated")
            data = np.frombuffer(blob, dtype=dtype, count=count, offset=offset)
            return _to_gaussians(data, [p for p, _ in props])
        offset += count * dtype.itemsize
    raise ValueError("PLY file has no 'vertex' element")


def _to_gaussians(data: np.ndarray, names: list[str]) -> GaussianSet:
    def cols(keys: list[str]) -> np.ndarray:
        missing = [key for key in keys if key not in names]
        if missing:
            raise ValueError(f"PLY vertex element lacks 3DGS properties {missing}")
        return np.stack([data[key].astype(np.float32) for key in keys], axis=1)

    n = len(data)
    n_rest = sum(1 for name in names if name.startswith("f_rest_"))
    if n_rest % 3:
        raise ValueError(f"PLY has {n_rest} f_rest properties; need 3 * (K - 1)")
    k = n_rest // 3 + 1
    sh_degree_of(k)
    rest = cols([f"f_rest_{i}" for i in range(n_rest)]) if n_rest else np.zeros((n, 0), "f4")
    sh = np.concatenate(
        [
            cols(["f_dc_0", "f_dc_1", "f_dc_2"])[:, None, :],
            rest.reshape(n, 3, k - 1).transpose(0, 2, 1),
        ],
        axis=1,
    )
    return GaussianSet(
        means=torch.from_numpy(cols(["x", "y", "z"])),
        log_scales=torch.from_numpy(cols(["scale_0", "scale_1", "scale_2"])),
        rotations=torch.from_numpy(cols(["rot_0", "rot_1", "rot_2", "rot_3"])),
        opacity_logits=torch.from_numpy(cols(["opacity"])[:, 0].copy()),
        sh=torch.from_numpy(np.ascontiguousarray(sh)),
    )


def read_ply(path: str | Path) -> GaussianSet:
    """Read a 3DGS .ply file (see read_ply_bytes)."""
    return read_ply_bytes(Path(path).read_bytes())
