"""Object meshes users upload with a job (`object_mesh.<name>`): the format sniffed from the
bytes, limits on bytes, triangles, vertices and texture pixels read from the file's headers
before anything is loaded, then loading and the volume check in a bounded child process, and
the asset build (scale to `size_m`, CoACD pieces cached by content hash) in another one."""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import re
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.core import child
from services.core.child import ChildGaveNoAnswer, ChildTimedOut, run_json_child
from services.core.errors import InvalidInput
from services.core.manifest import UPLOAD_ASSET_PATTERN

MESH_FORMATS = ("glb", "gltf", "obj", "ply", "stl")
# The suffix a stored mesh gets, by sniffed format (trimesh picks its loader by suffix).
FORMAT_SUFFIX = {fmt: f".{fmt}" for fmt in MESH_FORMATS}
UPLOAD_ASSET = re.compile(UPLOAD_ASSET_PATTERN.replace("upload:", "upload:(", 1).replace("$", ")$"))
_OBJ_KEYWORDS = {"v", "vt", "vn", "vp", "f", "l", "p", "o", "g", "s", "mtllib", "usemtl"}
_GLB_MAGIC = b"glTF"


@dataclass(frozen=True)
class MeshLimits:
    """What an uploaded mesh may hold, checked from its headers before it is loaded, and the
    bounds of the child process that loads it (wall seconds, bytes of address space)."""

    max_bytes: int = 64 * 1024**2
    max_triangles: int = 500_000
    max_vertices: int = 500_000
    max_texture_pixels: int = 4096 * 4096
    load_timeout_s: float = 60.0
    load_memory_bytes: int = 2 * 1024**3

    @classmethod
    def from_settings(cls, settings) -> MeshLimits:
        return cls(
            max_bytes=settings.max_mesh_bytes,
            max_triangles=settings.max_mesh_triangles,
            max_vertices=settings.max_mesh_vertices,
            max_texture_pixels=settings.max_mesh_texture_pixels,
            load_timeout_s=max(settings.probe_timeout_s, 30.0),
            load_memory_bytes=max(settings.probe_memory_bytes, 2 * 1024**3),
        )


@dataclass(frozen=True)
class MeshCounts:
    """What the headers declare: format, triangles, vertices, texture pixels (all images)."""

    format: str
    triangles: int
    vertices: int
    texture_pixels: int = 0


@dataclass(frozen=True)
class MeshCheck:
    """A mesh that loaded: its counts after loading, extents in its own units, whether it is
    watertight, its volume (of the convex hull when it is not watertight) and texture."""

    triangles: int
    vertices: int
    extents: tuple[float, float, float]
    watertight: bool
    volume: float
    textured: bool

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def upload_asset_name(asset: str) -> str | None:
    """The part name in an `"asset": "upload:<name>"`, else None."""
    match = UPLOAD_ASSET.match(asset)
    return match.group(1) if match else None


def _refuse(part: str, message: str, **extra: Any) -> InvalidInput:
    return InvalidInput(
        f"{part}: {message}", errors=[{"path": f"body.{part}", "message": message, **extra}]
    )


def sniff_mesh(head: bytes, filename: str = "") -> str | None:
    """The mesh format ("glb", "gltf", "obj", "ply", "stl") from the first bytes (a binary STL
    has no magic: it is taken from the file name's .stl), else None."""
    if head.startswith(_GLB_MAGIC):
        return "glb"
    if head.startswith((b"ply\n", b"ply\r\n")):
        return "ply"
    text = head.lstrip()
    if text.startswith(b"{"):
        return "gltf"
    if text.startswith(b"solid") and b"facet" in head:
        return "stl"
    try:
        lines = head.decode("utf-8").splitlines()
    except UnicodeDecodeError:
        lines = []
    tokens = [line.split()[0] for line in lines[:-1] if line.strip()]  # the last may be cut
    known = all(t in _OBJ_KEYWORDS or t.startswith("#") for t in tokens)
    if known and any(t in ("v", "f") for t in tokens):
        return "obj"
    if filename.lower().endswith(".stl") and len(head) >= 84:
        return "stl"
    return None


def count_mesh(path: Path, fmt: str, *, part: str, limits: MeshLimits = MeshLimits()) -> MeshCounts:
    """Reads what `path` declares (never the geometry into memory) and refuses it with an
    InvalidInput naming the part when it is over a limit, references files outside itself, or
    its headers cannot be read."""
    size = path.stat().st_size
    if size > limits.max_bytes:
        raise _refuse(
            part,
            f"is {size} bytes, over the limit of {limits.max_bytes} (DREAM_MAX_MESH_BYTES)",
            limit="DREAM_MAX_MESH_BYTES",
            value=size,
        )
    try:
        counts = _COUNTERS[fmt](path, size, part, limits)
    except InvalidInput:
        raise
    except (ValueError, KeyError, IndexError, TypeError, struct.error, UnicodeDecodeError) as exc:
        raise _refuse(part, f"unreadable {fmt} mesh: {exc}") from None
    for value, limit, setting in (
        (counts.triangles, limits.max_triangles, "DREAM_MAX_MESH_TRIANGLES"),
        (counts.vertices, limits.max_vertices, "DREAM_MAX_MESH_VERTICES"),
        (counts.texture_pixels, limits.max_texture_pixels, "DREAM_MAX_MESH_TEXTURE_PIXELS"),
    ):
        if value > limit:
            what = setting.removeprefix("DREAM_MAX_MESH_").lower().replace("_", " ")
            raise _refuse(
                part,
                f"declares {value} {what}, over the limit of {limit} ({setting})",
                limit=setting,
                value=value,
            )
    if counts.triangles == 0:
        raise _refuse(part, f"{fmt} mesh has no triangles")
    return counts


def _count_obj(path: Path, size: int, part: str, limits: MeshLimits) -> MeshCounts:
    vertices = triangles = 0
    with path.open("rb") as fh:
        for line in fh:
            if line.startswith(b"v "):
                vertices += 1
            elif line.startswith(b"f "):
                triangles += max(0, len(line.split()) - 3)
            elif line.startswith(b"mtllib"):
                _check_reference(line[6:].strip().decode("utf-8", "replace"), part)
    return MeshCounts("obj", triangles, vertices)


def _check_reference(name: str, part: str) -> None:
    """A mesh may name a companion file only by a bare name (it is never found: the upload is
    one file); a path could make the loader read the worker's files."""
    if "/" in name or "\\" in name or name.startswith(".") or ":" in name:
        raise _refuse(part, f"references a file outside itself ({name!r}); embed textures (GLB)")


def _count_ply(path: Path, size: int, part: str, limits: MeshLimits) -> MeshCounts:
    vertices = faces = 0
    with path.open("rb") as fh:
        for _ in range(10_000):
            line = fh.readline(4096)
            if not line:
                raise ValueError("no end_header")
            words = line.split()
            if words[:2] == [b"element", b"vertex"]:
                vertices = int(words[2])
            elif words[:2] == [b"element", b"face"]:
                faces = int(words[2])
            elif words[:2] in ([b"comment", b"TextureFile"], [b"obj_info", b"TextureFile"]):
                _check_reference(b" ".join(words[2:]).decode("utf-8", "replace"), part)
            elif words[:1] == [b"end_header"]:
                break
        else:
            raise ValueError("header longer than 10000 lines")
    return MeshCounts("ply", faces, vertices)


def _count_stl(path: Path, size: int, part: str, limits: MeshLimits) -> MeshCounts:
    with path.open("rb") as fh:
        head = fh.read(84)
        if len(head) == 84:
            (n,) = struct.unpack("<I", head[80:84])
            if 84 + 50 * n == size:
                return MeshCounts("stl", n, 3 * n)
        if not head.lstrip().startswith(b"solid"):
            raise ValueError(f"binary STL of {size} bytes does not hold its declared triangles")
        fh.seek(0)
        facets = sum(line.lstrip().startswith(b"facet") for line in fh)
    return MeshCounts("stl", facets, 3 * facets)


def _count_gltf_json(path: Path, size: int, part: str, limits: MeshLimits) -> MeshCounts:
    with path.open("rb") as fh:
        document = json.loads(fh.read())
    return _count_gltf(document, None, part, "gltf")


def _count_glb(path: Path, size: int, part: str, limits: MeshLimits) -> MeshCounts:
    with path.open("rb") as fh:
        magic, _version, length = struct.unpack("<4sII", fh.read(12))
        if magic != _GLB_MAGIC or length > size:
            raise ValueError(f"GLB header declares {length} bytes, the file has {size}")
        json_length, json_type = struct.unpack("<II", fh.read(8))
        if json_type != 0x4E4F534A or json_length > size:
            raise ValueError("the first GLB chunk is not JSON")
        document = json.loads(fh.read(json_length))
        binary = b""
        chunk = fh.read(8)
        if len(chunk) == 8:
            bin_length, bin_type = struct.unpack("<II", chunk)
            if bin_type == 0x004E4942 and bin_length <= size:
                binary = fh.read(bin_length)
    return _count_gltf(document, binary, part, "glb")


def _count_gltf(document: dict, binary: bytes | None, part: str, fmt: str) -> MeshCounts:
    """Vertices and triangles of every mesh primitive, times the nodes that instance the mesh
    (trimesh flattens the scene), and the pixels of every image, read from its header."""
    accessors = document.get("accessors", [])
    for item in (*document.get("buffers", []), *document.get("images", [])):
        uri = item.get("uri")
        if uri is not None and not str(uri).startswith("data:"):
            raise _refuse(part, f"references a file outside itself ({uri!r}); embed it (GLB)")
    uses: dict[int, int] = {}
    for node in document.get("nodes", []):
        if "mesh" in node:
            uses[int(node["mesh"])] = uses.get(int(node["mesh"]), 0) + 1
    vertices = triangles = 0
    for index, mesh in enumerate(document.get("meshes", [])):
        copies = uses.get(index, 1)
        for primitive in mesh.get("primitives", []):
            count = int(accessors[int(primitive["attributes"]["POSITION"])]["count"])
            vertices += copies * count
            if "indices" in primitive:
                count = int(accessors[int(primitive["indices"])]["count"])
            triangles += copies * (count // 3)
    pixels = 0
    views = document.get("bufferViews", [])
    for image in document.get("images", []):
        if "uri" in image:
            data = _data_uri_head(str(image["uri"]))
        else:
            view = views[int(image["bufferView"])]
            start = int(view.get("byteOffset", 0))
            data = (binary or b"")[start : start + int(view["byteLength"])]
        pixels += _image_pixels(data, part)
    return MeshCounts(fmt, triangles, vertices, pixels)


def _data_uri_head(uri: str) -> bytes:
    """The first bytes of a base64 data URI (enough for an image header)."""
    payload = uri.split(",", 1)[1] if "," in uri else ""
    return base64.b64decode(payload[: 1 << 16] + "=" * (-len(payload[: 1 << 16]) % 4))


def _image_pixels(data: bytes, part: str) -> int:
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:  # lazy: the header only
                width, height = image.size
    except Image.DecompressionBombError:
        return 1 << 40
    except Exception as exc:  # PIL raises many types for a broken header
        raise _refuse(part, f"holds a texture with an unreadable image header: {exc}") from None
    return width * height


_COUNTERS = {
    "obj": _count_obj,
    "ply": _count_ply,
    "stl": _count_stl,
    "gltf": _count_gltf_json,
    "glb": _count_glb,
}


class _NoFiles:
    """A trimesh resolver that finds nothing: an uploaded mesh never reads another file."""

    def get(self, key):
        raise FileNotFoundError(key)

    def keys(self):
        return []

    def namespaced(self, namespace):
        return self

    def write(self, name, data):
        raise PermissionError(name)

    def __getitem__(self, key):
        return self.get(key)

    def __contains__(self, key):
        return False


def load_uploaded_mesh(path: Path, fmt: str):
    """The mesh in `path` as one trimesh.Trimesh (scene flattened), loaded with no access to
    any other file."""
    import trimesh

    with path.open("rb") as fh:
        return trimesh.load(fh, file_type=fmt, force="mesh", resolver=_NoFiles())


def inspect_mesh(path: Path, fmt: str, limits: MeshLimits = MeshLimits()) -> MeshCheck:
    """Loads the mesh (in this process) and measures it; ValueError when it is empty or over
    the limits once loaded."""
    import trimesh

    mesh = load_uploaded_mesh(path, fmt)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("no triangles")
    if len(mesh.faces) > limits.max_triangles or len(mesh.vertices) > limits.max_vertices:
        raise ValueError(
            f"{len(mesh.faces)} triangles / {len(mesh.vertices)} vertices once loaded, over the "
            "limits (DREAM_MAX_MESH_TRIANGLES / DREAM_MAX_MESH_VERTICES)"
        )
    extents = tuple(float(v) for v in mesh.extents)
    watertight = bool(mesh.is_watertight)
    if min(extents) <= 1e-9 * max(max(extents), 1e-30):
        volume = 0.0
    elif watertight:
        volume = abs(float(mesh.volume))
    else:
        try:
            volume = float(mesh.convex_hull.volume)
        except Exception:  # qhull refuses flat or degenerate input
            volume = 0.0
    return MeshCheck(
        triangles=len(mesh.faces),
        vertices=len(mesh.vertices),
        extents=extents,
        watertight=watertight,
        volume=volume,
        textured=getattr(mesh.visual, "kind", None) == "texture",
    )


def check_uploaded_mesh(
    path: Path, *, part: str, filename: str = "", limits: MeshLimits = MeshLimits()
) -> tuple[MeshCounts, MeshCheck]:
    """The whole check of one uploaded mesh: sniffed, counted from headers, then loaded in a
    child process capped at limits.load_memory_bytes / load_timeout_s. Raises InvalidInput
    naming the part (not a mesh, over a limit, unreadable, zero volume)."""
    path = Path(path)
    with path.open("rb") as fh:
        head = fh.read(4096)
    fmt = sniff_mesh(head, filename)
    if fmt is None:
        raise _refuse(part, f"is not a mesh ({', '.join(MESH_FORMATS)})")
    counts = count_mesh(path, fmt, part=part, limits=limits)
    answer = _run_child(
        {"do": "inspect", "path": str(path.resolve()), "format": fmt, "limits": _limits(limits)},
        timeout_s=limits.load_timeout_s,
    )
    if "error" in answer:
        raise _refuse(part, f"unreadable {fmt} mesh: {answer['error']}")
    check = MeshCheck(**{**answer["check"], "extents": tuple(answer["check"]["extents"])})
    if not check.volume > 0:
        raise _refuse(
            part,
            f"has zero volume (extents {', '.join(f'{e:.4g}' for e in check.extents)}): "
            "a flat or degenerate mesh cannot be a rigid object",
        )
    return counts, check


def build_uploaded_asset(
    name: str, path: Path, fmt: str, size_m: tuple[float, float, float], *, timeout_s: float = 600
) -> None:
    """Builds the library asset `name` from an uploaded mesh (scaled per axis to `size_m`,
    convex pieces by CoACD or V-HACD) into the asset cache, in a child process: CoACD cannot
    share a process with open3d, which the reconstruction stages load. The cache is keyed by
    the mesh's content hash, so a second build of the same bytes and size costs nothing."""
    answer = _run_child(
        {
            "do": "build",
            "name": name,
            "path": str(Path(path).resolve()),
            "format": fmt,
            "size_m": list(size_m),
        },
        timeout_s=timeout_s,
        memory_bytes=None,
    )
    if "error" in answer:
        raise InvalidInput(f"object mesh {name!r} could not be built: {answer['error']}")


def _limits(limits: MeshLimits) -> dict[str, Any]:
    return dataclasses.asdict(limits)


def _run_child(request: dict, *, timeout_s: float, memory_bytes: int | None = 0) -> dict:
    if memory_bytes == 0:
        memory_bytes = request["limits"]["load_memory_bytes"]
    try:
        return run_json_child(
            _MESH_CHILD, {**request, "memory_bytes": memory_bytes}, timeout_s=timeout_s
        )
    except ChildTimedOut:
        return {"error": f"loading took longer than {timeout_s:g} s"}
    except ChildGaveNoAnswer as exc:
        return {
            "error": f"the loader exited with status {exc.returncode} "
            f"(out of memory at {memory_bytes} bytes?) {exc.stderr_tail}".strip()
        }


_MESH_CHILD = "from services.assets.uploaded import _child; _child()"


def _child() -> None:
    """The child side of check_uploaded_mesh / build_uploaded_asset: JSON in, one JSON line out."""
    request = child.read_request("memory_bytes")
    cap = request.get("memory_bytes")
    path, fmt = Path(request["path"]), request["format"]
    try:
        if request["do"] == "inspect":
            check = inspect_mesh(path, fmt, MeshLimits(**request["limits"]))
            reply: dict[str, Any] = {"check": check.to_dict()}
        else:
            _build_in_child(request["name"], path, fmt, tuple(request["size_m"]))
            reply = {"built": request["name"]}
    except MemoryError:
        reply = {"error": f"out of memory at {cap} bytes"}
    except Exception as exc:  # reported to the parent as data
        reply = {"error": f"{type(exc).__name__}: {exc}"}
    child.answer(reply)


def _build_in_child(name: str, path: Path, fmt: str, size_m: tuple[float, float, float]) -> None:
    from services.assets.library import register_asset_from_mesh

    register_asset_from_mesh(name, oriented_mesh_path(path, fmt), size_m)


def oriented_mesh_path(path: Path, fmt: str) -> Path:
    """The uploaded mesh in the manifest's frame (+Z up), as a file the library loads by suffix.
    glTF is +Y up by its specification, so a GLB/glTF is turned +90 deg about X (its +Y becomes
    +Z) and written once beside the upload as `<name>.zup.glb` (textures kept); `size_m` then
    applies to the axes the user sees upright. OBJ, PLY and STL carry no convention and are
    taken as Z-up."""
    if fmt not in ("glb", "gltf"):
        return stored_mesh_path(path, fmt)
    target = Path(path).with_name(Path(path).name + ".zup.glb")
    if not target.exists():
        import numpy as np

        mesh = load_uploaded_mesh(Path(path), fmt)
        y_up_to_z_up = np.array(
            [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0, 0, 0, 1.0]]
        )
        mesh.apply_transform(y_up_to_z_up)
        partial = target.with_name(target.name + f".{os.getpid()}.part")
        partial.write_bytes(mesh.export(file_type="glb"))
        os.replace(partial, target)
    return target


def stored_mesh_path(path: Path, fmt: str) -> Path:
    """`path` itself when its suffix names its format, else a link beside it that does (the
    library and trimesh pick the loader by suffix)."""
    path = Path(path)
    suffix = FORMAT_SUFFIX[fmt]
    if path.suffix.lower() == suffix:
        return path
    target = path.with_name(path.name + suffix)
    if not target.exists():
        os.link(path, target)
    return target
