"""MJCF -> URDF conversion for robot arms and grippers that pybullet cannot load as MJCF:
bodies, joints, inertials and geoms with MuJoCo's default-class semantics, frames kept exact."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from services.core.geometry import rotation_from_wxyz

# Bump when the output for the same sources changes (cache keys include it).
CONVERTER_VERSION = 2
# Collision hulls: at most this far (meters) inside the full mesh's hull, or this many vertices.
HULL_TOLERANCE_M = 0.001
HULL_MAX_VERTICES = 160

_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)


@dataclass(frozen=True)
class UrdfConversion:
    """What a conversion wrote: the URDF and the MJCF facts a URDF cannot hold."""

    urdf: Path
    # Body pairs the MJCF excluded from contact (<contact><exclude>): self-collision filters.
    collision_exclude_pairs: tuple[tuple[str, str], ...] = ()

    def save(self) -> None:
        meta = {
            "converter_version": CONVERTER_VERSION,
            "collision_exclude_pairs": [list(p) for p in self.collision_exclude_pairs],
        }
        (self.urdf.parent / "conversion.json").write_text(json.dumps(meta, indent=2))

    @classmethod
    def load(cls, urdf: Path) -> UrdfConversion:
        meta = json.loads((urdf.parent / "conversion.json").read_text())
        pairs = tuple((a, b) for a, b in meta["collision_exclude_pairs"])
        return cls(urdf=urdf, collision_exclude_pairs=pairs)


def convert_mjcf_to_urdf(
    mjcf: Path,
    out_dir: Path,
    *,
    attach: Sequence[tuple[Path, str]] = (),
    robot_name: str | None = None,
    joint_limits: Mapping[str, tuple[float, float]] | None = None,
    joint_velocity: Mapping[str, float] | None = None,
    default_velocity: float = 3.14,
    default_effort: float = 50.0,
    visual_groups: Sequence[int] = (1, 2),
) -> UrdfConversion:
    """Write `out_dir/robot.urdf` (meshes copied to `out_dir/meshes/`, referenced relatively).

    mjcf: the robot's MJCF file; its worldbody must hold exactly one top-level body, which
      becomes the URDF root (its pose in the MJCF world is dropped).
    attach: (mjcf file, body name) pairs: the file's top-level bodies become children of that
      body, the way robosuite mounts a gripper on an arm's hand body.
    joint_limits: radians/meters replacing (or supplying, for unlimited joints) MJCF ranges.
    joint_velocity: per-joint URDF velocity limit; others get `default_velocity`.
    visual_groups: geom groups exported as visuals (robosuite: 0 = collision only).
    Every URDF link frame equals its MJCF body frame; joints with an anchor (`pos`) or several
    joints per body go through extra `<body>__<joint>` links.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    writer = _UrdfWriter(
        out_dir,
        joint_limits=dict(joint_limits or {}),
        joint_velocity=dict(joint_velocity or {}),
        default_velocity=default_velocity,
        default_effort=default_effort,
        visual_groups=set(visual_groups),
    )
    main = _Mjcf(mjcf)
    extras = [(_Mjcf(path), body) for path, body in attach]
    for model, _ in extras:
        writer.efforts.update(model.motor_efforts())
    writer.efforts.update(main.motor_efforts())

    tops = main.worldbody.findall("body")
    if len(tops) != 1:
        raise ValueError(f"{mjcf}: worldbody needs exactly one top-level body, has {len(tops)}")
    mounts: dict[str, list[tuple[_Mjcf, ET.Element]]] = {}
    for model, body in extras:
        mounts.setdefault(body, []).extend((model, b) for b in model.worldbody.findall("body"))
    root_name = writer.body(main, tops[0], parent=None, childclass="main", mounts=mounts)
    if mounts:
        raise ValueError(f"attach: no body named {', '.join(sorted(mounts))} in {mjcf}")

    urdf = out_dir / "robot.urdf"
    robot = ET.Element("robot", name=robot_name or main.root.get("model", root_name))
    robot.extend(writer.materials.values())
    robot.extend(writer.elements)
    ET.indent(robot)
    urdf.write_text(ET.tostring(robot, encoding="unicode") + "\n")
    pairs = tuple(p for model in [main, *(m for m, _ in extras)] for p in model.exclude_pairs())
    result = UrdfConversion(urdf=urdf, collision_exclude_pairs=pairs)
    result.save()
    return result


def mjcf_source_files(mjcf: Path) -> list[Path]:
    """The MJCF file and every mesh file it references (what a conversion reads)."""
    model = _Mjcf(mjcf)
    return [mjcf, *(file for file, _ in model.meshes.values())]


# --------------------------------------------------------------------------------------------
# Pose math (pure functions; quaternions wxyz).


def reduced_hull(points: np.ndarray, tolerance: float, max_vertices: int) -> np.ndarray:
    """A subset of `points` (N, 3) whose convex hull leaves no point more than `tolerance`
    outside (or has max_vertices points): the axis extremes, then repeatedly the point
    farthest outside the current hull."""
    from scipy.spatial import ConvexHull

    points = np.asarray(points, dtype=np.float64)
    if len(points) <= 8:
        return points
    chosen = list(
        dict.fromkeys(
            int(i) for a in range(3) for i in (points[:, a].argmin(), points[:, a].argmax())
        )
    )
    far = np.linalg.norm(points - points[chosen].mean(axis=0), axis=1)
    chosen += [i for i in np.argsort(-far)[:4].tolist() if i not in chosen]
    while len(chosen) < min(max_vertices, len(points)):
        planes = ConvexHull(points[chosen]).equations  # n . x + d <= 0 inside
        outside = (points @ planes[:, :3].T + planes[:, 3]).max(axis=1)
        worst = int(np.argmax(outside))
        if outside[worst] <= tolerance:
            break
        chosen.append(worst)
    return points[chosen]


def _transform(xyz: Sequence[float], rot: np.ndarray | None = None) -> np.ndarray:
    """4x4 transform of a translation and an optional 3x3 rotation."""
    t = np.eye(4)
    t[:3, 3] = xyz
    if rot is not None:
        t[:3, :3] = rot
    return t


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    n = np.linalg.norm(axis)
    return Rotation.from_rotvec(axis / n * angle).as_matrix()


def _origin(parent: ET.Element, t: np.ndarray) -> None:
    """URDF <origin> of a 4x4 transform (rpy = fixed-axis X, Y, Z)."""
    rpy = Rotation.from_matrix(t[:3, :3]).as_euler("xyz")
    ET.SubElement(parent, "origin", xyz=_fmt(t[:3, 3]), rpy=_fmt(rpy))


def _massless(link: ET.Element) -> None:
    """An explicit zero mass: pybullet gives links without <inertial> 1 kg."""
    el = ET.SubElement(link, "inertial")
    ET.SubElement(el, "mass", value="0.0")
    ET.SubElement(el, "inertia", ixx="0.0", iyy="0.0", izz="0.0", ixy="0.0", ixz="0.0", iyz="0.0")


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def _floats(text: str | None) -> list[float] | None:
    return None if text is None else [float(v) for v in text.split()]


# --------------------------------------------------------------------------------------------
# One MJCF file: compiler settings, default classes, assets.


class _Mjcf:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.root = ET.parse(path).getroot()
        if self.root.find(".//include") is not None:
            raise ValueError(f"{path}: <include> is not supported")
        compiler = self.root.find("compiler")
        c = compiler.attrib if compiler is not None else {}
        self.degrees = c.get("angle", "degree") == "degree"
        self.autolimits = c.get("autolimits", "true") == "true"
        self.eulerseq = c.get("eulerseq", "xyz")
        self.meshdir = path.parent / c.get("meshdir", c.get("assetdir", ""))
        self.classes = self._parse_defaults()
        self.worldbody = self.root.find("worldbody")
        self.meshes: dict[str, tuple[Path, tuple[float, float, float]]] = {}
        self.material_rgba: dict[str, tuple[float, ...]] = {}
        for asset in self.root.findall("asset"):
            for mesh in asset.findall("mesh"):
                a = self.attrs(mesh, mesh.get("class", "main"))
                file = Path(a["file"])
                name = a.get("name", file.stem)
                scale = tuple(_floats(a.get("scale")) or (1.0, 1.0, 1.0))
                self.meshes[name] = (file if file.is_absolute() else self.meshdir / file, scale)
            for mat in asset.findall("material"):
                a = self.attrs(mat, mat.get("class", "main"))
                self.material_rgba[a["name"]] = tuple(_floats(a.get("rgba")) or (1, 1, 1, 1))

    def _parse_defaults(self) -> dict[str, dict[str, dict[str, str]]]:
        """Class name -> element tag -> attributes, nested classes inheriting their parents'."""
        classes: dict[str, dict[str, dict[str, str]]] = {"main": {}}

        def walk(node: ET.Element, name: str, inherited: dict[str, dict[str, str]]) -> None:
            own = {tag: dict(attrs) for tag, attrs in inherited.items()}
            for child in node:
                if child.tag != "default":
                    own[child.tag] = {**own.get(child.tag, {}), **child.attrib}
            classes[name] = own
            for child in node.findall("default"):
                walk(child, child.get("class", "main"), own)

        top = self.root.find("default")
        if top is not None:
            walk(top, top.get("class", "main"), {})
        return classes

    def attrs(self, element: ET.Element, childclass: str) -> dict[str, str]:
        """An element's attributes with its class defaults filled in (MuJoCo precedence)."""
        cls = element.get("class", childclass)
        if cls not in self.classes:
            raise ValueError(f"{self.path}: unknown default class {cls!r}")
        return {**self.classes[cls].get(element.tag, {}), **element.attrib}

    def angle(self, value: float) -> float:
        return float(np.deg2rad(value)) if self.degrees else value

    def frame(self, a: Mapping[str, str]) -> np.ndarray:
        """4x4 pose of an element relative to its parent body from pos + one orientation."""
        rot = np.eye(3)
        if "quat" in a:
            # A non-unit quat is normalised, as MuJoCo does.
            rot = rotation_from_wxyz(_floats(a["quat"]), rounding="scipy")
        elif "axisangle" in a:
            v = _floats(a["axisangle"])
            rot = _axis_angle(np.array(v[:3]), self.angle(v[3]))
        elif "euler" in a:
            # MuJoCo: lower case = rotating axes; scipy: upper case = rotating axes.
            angles = [self.angle(v) for v in _floats(a["euler"])]
            rot = Rotation.from_euler(self.eulerseq.swapcase(), angles).as_matrix()
        elif "xyaxes" in a:
            v = np.array(_floats(a["xyaxes"]))
            x = v[:3] / np.linalg.norm(v[:3])
            y = v[3:] - x * (x @ v[3:])
            y /= np.linalg.norm(y)
            rot = np.column_stack([x, y, np.cross(x, y)])
        elif "zaxis" in a:
            z = np.array(_floats(a["zaxis"]))
            rot = Rotation.align_vectors([z / np.linalg.norm(z)], [[0.0, 0.0, 1.0]])[0]
            rot = rot.as_matrix()
        return _transform(_floats(a.get("pos")) or (0.0, 0.0, 0.0), rot)

    def motor_efforts(self) -> dict[str, float]:
        """Joint name -> |torque| bound of a <motor> acting on it directly."""
        efforts: dict[str, float] = {}
        for act in self.root.findall("actuator/motor"):
            a = self.attrs(act, act.get("class", "main"))
            rng = _floats(a.get("forcerange")) or _floats(a.get("ctrlrange"))
            if "joint" in a and rng:
                gear = (_floats(a.get("gear")) or [1.0])[0]
                efforts[a["joint"]] = max(abs(v) for v in rng) * abs(gear)
        return efforts

    def exclude_pairs(self) -> list[tuple[str, str]]:
        return [(e.get("body1"), e.get("body2")) for e in self.root.findall("contact/exclude")]


# --------------------------------------------------------------------------------------------
# URDF output.


@dataclass
class _UrdfWriter:
    out_dir: Path
    joint_limits: dict[str, tuple[float, float]]
    joint_velocity: dict[str, float]
    default_velocity: float
    default_effort: float
    visual_groups: set[int]
    efforts: dict[str, float] = field(default_factory=dict)
    elements: list[ET.Element] = field(default_factory=list)
    materials: dict[str, ET.Element] = field(default_factory=dict)
    links: set[str] = field(default_factory=set)
    copied: dict[Path, str] = field(default_factory=dict)

    def body(
        self,
        model: _Mjcf,
        body: ET.Element,
        parent: str | None,
        childclass: str,
        mounts: dict[str, list[tuple[_Mjcf, ET.Element]]],
    ) -> str:
        name = body.get("name") or f"body{len(self.links)}"
        childclass = body.get("childclass", childclass)
        if name in self.links:
            raise ValueError(f"duplicate body name {name!r}")
        if body.find("freejoint") is not None:
            raise ValueError(f"{model.path}: body {name!r} has a free joint")
        if parent is not None:
            self._joints(model, body, name, parent, model.frame(body.attrib), childclass)
        self._link(model, body, name, childclass)
        for child in body.findall("body"):
            self.body(model, child, name, childclass, mounts)
        for other, child in mounts.pop(name, []):
            self.body(other, child, name, "main", mounts)
        return name

    def _joints(
        self,
        model: _Mjcf,
        body: ET.Element,
        name: str,
        parent: str,
        parent_T_body: np.ndarray,
        childclass: str,
    ) -> None:
        """Joints from `parent` into `name`; MuJoCo applies a body's joints in order, each
        about its anchor: body = parent_T_body * prod(T(p) R(q - ref) T(-p))."""
        joints = [model.attrs(j, childclass) for j in body.findall("joint")]
        if not joints:
            self._joint(f"{parent}_to_{name}", "fixed", parent, name, parent_T_body)
            return
        pending, link = parent_T_body, parent
        for i, j in enumerate(joints):
            jname = j.get("name") or f"{name}_joint{i}"
            kind = j.get("type", "hinge")
            if kind not in ("hinge", "slide"):
                raise ValueError(f"{model.path}: joint {jname!r} of type {kind!r} not supported")
            axis = np.array(_floats(j.get("axis")) or (0.0, 0.0, 1.0))
            axis /= np.linalg.norm(axis)
            anchor = np.array(_floats(j.get("pos")) or (0.0, 0.0, 0.0))
            ref = float(j.get("ref", 0.0))
            shift = _transform(anchor)
            if kind == "hinge":
                ref = model.angle(ref)
                shift[:3, :3] = _axis_angle(axis, -ref) if ref else np.eye(3)
            else:
                shift[:3, 3] -= ref * axis
            last = i == len(joints) - 1 and not anchor.any()
            child = name if last else f"{name}__{jname}"
            if not last:
                self._empty_link(child)
            self._joint(
                jname,
                kind,
                link,
                child,
                pending @ shift,
                axis=axis,
                limits=self._range(model, j),
                damping=float(j.get("damping", 0.0)),
                friction=float(j.get("frictionloss", 0.0)),
            )
            pending, link = _transform(-anchor), child
        if link != name:
            self._joint(f"{link}_to_{name}", "fixed", link, name, pending)

    def _range(self, model: _Mjcf, j: Mapping[str, str]) -> tuple[float, float] | None:
        name = j.get("name", "")
        if name in self.joint_limits:
            return self.joint_limits[name]
        limited = j.get("limited", "auto")
        has_range = "range" in j
        if limited == "true" or (limited == "auto" and model.autolimits and has_range):
            lo, hi = _floats(j["range"])
            if j.get("type", "hinge") == "hinge":
                lo, hi = model.angle(lo), model.angle(hi)
            return lo, hi
        return None

    def _joint(
        self, name, kind, parent, child, t, *, axis=None, limits=None, damping=0.0, friction=0.0
    ) -> None:
        urdf_kind = {"fixed": "fixed", "slide": "prismatic"}.get(kind, "revolute")
        if kind == "hinge" and limits is None:
            urdf_kind = "continuous"
        el = ET.Element("joint", name=name, type=urdf_kind)
        ET.SubElement(el, "parent", link=parent)
        ET.SubElement(el, "child", link=child)
        _origin(el, t)
        if axis is not None:
            ET.SubElement(el, "axis", xyz=_fmt(axis))
            lim = {
                "effort": repr(self.efforts.get(name, self.default_effort)),
                "velocity": repr(self.joint_velocity.get(name, self.default_velocity)),
            }
            if limits is not None:
                lim |= {"lower": repr(float(limits[0])), "upper": repr(float(limits[1]))}
            ET.SubElement(el, "limit", **lim)
            ET.SubElement(el, "dynamics", damping=repr(damping), friction=repr(friction))
        self.elements.append(el)

    def _empty_link(self, name: str) -> None:
        self.links.add(name)
        link = ET.Element("link", name=name)
        _massless(link)
        self.elements.append(link)

    def _link(self, model: _Mjcf, body: ET.Element, name: str, childclass: str) -> None:
        self.links.add(name)
        link = ET.Element("link", name=name)
        inertial = body.find("inertial")
        if inertial is not None:
            self._inertial(model, link, inertial)
        elif body.find("joint") is not None:
            raise ValueError(
                f"{model.path}: moving body {name!r} has no <inertial> "
                "(MuJoCo's inertia from geoms is not converted)"
            )
        else:
            _massless(link)
        for geom in body.findall("geom"):
            self._geom(model, link, model.attrs(geom, childclass), name)
        self.elements.append(link)

    def _inertial(self, model: _Mjcf, link: ET.Element, inertial: ET.Element) -> None:
        a = inertial.attrib
        t = model.frame(a)
        if "fullinertia" in a:
            xx, yy, zz, xy, xz, yz = _floats(a["fullinertia"])
            full = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
            diag, vecs = np.linalg.eigh(full)
            if np.linalg.det(vecs) < 0:
                vecs[:, 0] *= -1
            t[:3, :3] = t[:3, :3] @ vecs
        else:
            diag = _floats(a["diaginertia"])
        el = ET.SubElement(link, "inertial")
        _origin(el, t)
        ET.SubElement(el, "mass", value=repr(float(a["mass"])))
        ixx, iyy, izz = (repr(float(v)) for v in diag)
        ET.SubElement(el, "inertia", ixx=ixx, iyy=iyy, izz=izz, ixy="0.0", ixz="0.0", iyz="0.0")

    def _geom(self, model: _Mjcf, link: ET.Element, g: Mapping[str, str], body: str) -> None:
        kind = g.get("type", "sphere")
        size = _floats(g.get("size")) or [0.0, 0.0, 0.0]
        t = model.frame(g)
        if "fromto" in g:
            p0, p1 = np.split(np.array(_floats(g["fromto"])), 2)
            rot = Rotation.align_vectors([p1 - p0], [[0.0, 0.0, 1.0]])[0].as_matrix()
            t = _transform((p0 + p1) / 2, rot)
            size = [size[0], float(np.linalg.norm(p1 - p0)) / 2, 0.0]
        if kind == "mesh":
            file, scale = model.meshes[g["mesh"]]
            geometry = ("mesh", {"filename": self._copy_mesh(model, file), "scale": _fmt(scale)})
        elif kind == "box":
            geometry = ("box", {"size": _fmt(np.array(size[:3]) * 2)})
        elif kind == "sphere":
            geometry = ("sphere", {"radius": repr(size[0])})
        elif kind in ("cylinder", "capsule"):
            geometry = (kind, {"radius": repr(size[0]), "length": repr(2 * size[1])})
        else:
            raise ValueError(f"{model.path}: geom type {kind!r} in body {body!r} not supported")
        rgba = _floats(g.get("rgba"))
        if rgba is None or tuple(rgba) == _DEFAULT_RGBA:
            rgba = model.material_rgba.get(g.get("material", ""), rgba or _DEFAULT_RGBA)
        group = int(g.get("group", 0))
        collides = int(g.get("contype", 1)) or int(g.get("conaffinity", 1))
        if group in self.visual_groups and rgba[3] > 0:
            vis = ET.SubElement(link, "visual")
            _origin(vis, t)
            ET.SubElement(ET.SubElement(vis, "geometry"), geometry[0], **geometry[1])
            ET.SubElement(vis, "material", name=self._material(rgba))
        if collides:
            if kind == "mesh":
                hull = self._hull_mesh(model, file)
                geometry = ("mesh", {"filename": hull, "scale": _fmt(scale)})
            col = ET.SubElement(link, "collision")
            _origin(col, t)
            ET.SubElement(ET.SubElement(col, "geometry"), geometry[0], **geometry[1])

    def _material(self, rgba: Sequence[float]) -> str:
        name = "rgba_" + "_".join(f"{v:.3f}" for v in rgba)
        if name not in self.materials:
            mat = ET.Element("material", name=name)
            ET.SubElement(mat, "color", rgba=_fmt(rgba))
            self.materials[name] = mat
        return name

    def _hull_mesh(self, model: _Mjcf, file: Path) -> str:
        """A convex hull of the mesh with few vertices, beside the copied meshes: pybullet
        collides a link mesh as the hull of all its vertices, and support mapping over a
        thousand of them is most of the cost of a step and of a collision query."""
        rel = f"meshes/{model.path.stem}/{file.stem}.hull.stl"
        dest = self.out_dir / rel
        if not dest.exists():
            import trimesh

            points = trimesh.load(file, force="mesh", process=False).convex_hull.vertices
            reduced = reduced_hull(points, HULL_TOLERANCE_M, HULL_MAX_VERTICES)
            dest.parent.mkdir(parents=True, exist_ok=True)
            trimesh.convex.convex_hull(reduced).export(dest)
        return rel

    def _copy_mesh(self, model: _Mjcf, file: Path) -> str:
        """Copy beside the URDF once; URDF paths are relative to the URDF's folder."""
        if file not in self.copied:
            rel = f"meshes/{model.path.stem}/{file.name}"
            if rel in self.copied.values():
                raise ValueError(f"two meshes would be copied to {rel}")
            dest = self.out_dir / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(file, dest)
            self.copied[file] = rel
        return self.copied[file]
