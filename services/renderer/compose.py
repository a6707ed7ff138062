"""Per-frame composition of a rendered observation: the robot-free background, the robot's
per-link splats posed by forward kinematics and the object splats posed by the recorded
object poses, concatenated into one Gaussian set and rasterised for the fixed camera (the
manifest's calibration) and the wrist camera (FK of its link + hand-eye). Where no
reconstruction is given, splats come from meshes (URDF visual meshes for the links, asset
meshes for objects, a box for the support): the documented fallback. Robot base frame,
meters, wxyz, OpenCV cameras."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property, partial
from itertools import pairwise
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
import trimesh

from services.assets import get_asset, rgba
from services.core.geometry import pose_matrix
from services.core.manifest import Cameras, Intrinsics, Pose
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription, SceneObject
from services.renderer.camera import Camera
from services.renderer.gaussians import (
    GaussianSet,
    concat_gaussians,
    matrix_to_quaternion,
    quaternion_multiply,
    sh_rotation_blocks,
    transform_gaussians,
)
from services.renderer.mesh_gaussians import mesh_to_gaussians
from services.renderer.raster import render
from services.robots.kinematics import RobotKinematics
from services.robots.link_meshes import robot_link_meshes

Array = npt.NDArray[np.float64]
SH_C0 = 0.28209479177387814
DEFAULT_LINK_RGB = (0.82, 0.82, 0.80)
# Static-background compositing: the background goes in front of the robot and objects only
# where its expected depth is nearer by more than this (a reconstructed support's Gaussians
# spread a centimetre or so about its surface; whatever rests on it is in front of it).
DEPTH_MARGIN_M = 0.03


def recolor(g: GaussianSet, rgb: Sequence[float], *, multiply: bool = False) -> GaussianSet:
    """The same Gaussians with their view-independent colour set to (or, with multiply,
    tinted by) rgb in [0, 1]."""
    sh = g.sh.clone()
    colour = sh[:, 0] * SH_C0 + 0.5
    tint = torch.as_tensor(rgb, dtype=sh.dtype)
    colour = colour * tint if multiply else tint.expand_as(colour)
    sh[:, 0] = (colour - 0.5) / SH_C0
    return GaussianSet(g.means, g.log_scales, g.rotations, g.opacity_logits, sh)


@dataclass(frozen=True)
class RobotRig:
    """Per-link Gaussians in each link's own frame, posable by FK."""

    links: Mapping[str, GaussianSet]

    @cached_property
    def _stacked(self) -> tuple[GaussianSet, tuple[str, ...], torch.Tensor, list[slice]]:
        """Every link's Gaussians in one set (links in order, SH padded to one degree), the
        link names, each Gaussian's link index and each link's rows."""
        names = tuple(self.links)
        sizes = [len(self.links[name].means) for name in names]
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        link_of = torch.repeat_interleave(torch.arange(len(names)), torch.tensor(sizes))
        rows = [slice(int(lo), int(hi)) for lo, hi in pairwise(bounds)]
        return concat_gaussians([self.links[n] for n in names]), names, link_of, rows

    def posed(self, link_poses: Mapping[str, Array]) -> GaussianSet:
        """All links' Gaussians in the base frame; link_poses: link -> base_from_link 4x4.
        What transform_gaussians does per link, for all links in one pass (rotations,
        quaternions and SH rotation blocks computed per link as a batch, then gathered)."""
        g, names, link_of, rows = self._stacked
        mats = np.stack([np.asarray(link_poses[name], dtype=np.float64) for name in names])
        r = mats[:, :3, :3]
        eye = np.broadcast_to(np.eye(3), r.shape)
        if not (
            np.isfinite(mats).all()
            and np.allclose(np.einsum("lij,lkj->lik", r, r), eye, atol=1e-5)
            and (np.linalg.det(r) > 0).all()
        ):
            raise ValueError("link poses must be finite rigid transforms (proper rotations)")
        as_t = partial(torch.as_tensor, dtype=g.dtype, device=g.device)
        r_t, t_t = as_t(r), as_t(mats[:, :3, 3])
        q_t = as_t(np.stack([matrix_to_quaternion(m) for m in r]))
        rotations = quaternion_multiply(q_t[link_of], g.rotations)
        means = torch.empty_like(g.means)
        for k, rows_l in enumerate(rows):
            torch.addmm(t_t[k], g.means[rows_l], r_t[k].T, out=means[rows_l])
        sh = g.sh
        if sh.shape[1] > 1:
            blocks = as_t(sh_rotation_blocks(r, sh.shape[1]))
            sh = torch.empty_like(g.sh)
            sh[:, :1] = g.sh[:, :1]
            for d, rows_l in zip(blocks, rows, strict=True):
                sh[rows_l, 1:] = torch.einsum("ij,njc->nic", d, g.sh[rows_l, 1:])
        return GaussianSet(means, g.log_scales, rotations, g.opacity_logits, sh)

    def __len__(self) -> int:
        return sum(len(g.means) for g in self.links.values())


def _urdf_visual_colours(urdf: Path) -> dict[str, list[tuple[float, float, float] | None]]:
    """link -> per-<visual> rgb from its <material><color rgba> (None where absent); named
    materials defined at the top level are resolved."""
    root = ET.parse(urdf).getroot()
    named = {}
    for m in root.findall("material"):
        c = m.find("color")
        if c is not None and m.get("name"):
            named[m.get("name")] = tuple(float(v) for v in c.get("rgba", "1 1 1 1").split()[:3])
    out: dict[str, list] = {}
    for link in root.findall("link"):
        colours = []
        for visual in link.findall("visual"):
            if visual.find("geometry/mesh") is None:
                continue
            m = visual.find("material")
            rgb = None
            if m is not None:
                c = m.find("color")
                if c is not None:
                    rgb = tuple(float(v) for v in c.get("rgba", "1 1 1 1").split()[:3])
                else:
                    rgb = named.get(m.get("name", ""))
            colours.append(rgb)
        out[link.get("name")] = colours
    return out


def _descendants(urdf: Path, link: str) -> set[str]:
    """Links below `link` in the URDF's kinematic tree (not `link` itself)."""
    root = ET.parse(urdf).getroot()
    children: dict[str, list[str]] = {}
    for joint in root.findall("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        if parent is not None and child is not None:
            children.setdefault(parent.get("link"), []).append(child.get("link"))
    out: set[str] = set()
    frontier = list(children.get(link, []))
    while frontier:
        name = frontier.pop()
        if name not in out:
            out.add(name)
            frontier.extend(children.get(name, []))
    return out


def robot_rig_from_meshes(
    config: RobotConfig,
    *,
    spacing_m: float = 0.004,
    hand_spacing_m: float = 0.0015,
    tangent_sigma_ratio: float = 0.6,
    seed: int = 0,
) -> RobotRig:
    """The fallback rig: every link's URDF visual meshes sampled into Gaussians (colour from
    the mesh, else the URDF material, else light grey). Discs are kept small (std 0.6 x the
    spacing), and links beyond the wrist camera's link (the gripper, a few cm from that
    camera) are sampled at hand_spacing_m, so silhouettes stay on the links' outlines."""
    colours = _urdf_visual_colours(config.urdf)
    hand = _descendants(config.urdf, config.wrist_camera_link or config.ee_link)
    per_link: dict[str, list[GaussianSet]] = {}
    seen: dict[str, int] = {}
    rng = np.random.default_rng(seed)
    for lm in robot_link_meshes(config):
        k = seen.get(lm.link, 0)
        seen[lm.link] = k + 1
        mesh = trimesh.load(lm.path, force="mesh")
        mesh.apply_scale(lm.scale)
        mesh.apply_transform(lm.link_T_visual)
        g = mesh_to_gaussians(
            mesh,
            spacing_m=hand_spacing_m if lm.link in hand else spacing_m,
            seed=rng,
            tangent_sigma_ratio=tangent_sigma_ratio,
        )
        has_colour = getattr(mesh.visual, "kind", None) in ("texture", "vertex", "face")
        rgb = colours.get(lm.link, [])
        rgb = rgb[k] if k < len(rgb) else None
        if not has_colour or rgb is not None:
            g = recolor(g, rgb or DEFAULT_LINK_RGB)
        per_link.setdefault(lm.link, []).append(g)
    return RobotRig({name: concat_gaussians(parts) for name, parts in per_link.items()})


def object_gaussians(obj: SceneObject, *, spacing_m: float = 0.004, seed: int = 0) -> GaussianSet:
    """An object's Gaussians in its own frame at its metric size, coloured as the simulator
    shows it (an untextured asset takes the object's colour; a textured scan of another
    colour is tinted; a user's own texture never is)."""
    asset = get_asset(obj.asset)
    mesh = trimesh.load(asset.visual_mesh, force="mesh")
    mesh.apply_scale(asset.scale_for(obj.size_m))
    g = mesh_to_gaussians(mesh, spacing_m=spacing_m, seed=seed)
    wanted = obj.color or asset.default_color
    textured = getattr(mesh.visual, "kind", None) == "texture"
    if textured and asset.user_texture:
        return g
    if asset.texture_color is None and not textured:
        return recolor(g, rgba(wanted)[:3])
    if wanted not in (None, asset.texture_color):
        return recolor(g, rgba(wanted)[:3], multiply=True)
    return g


def support_gaussians(
    scene: SceneDescription, *, spacing_m: float = 0.01, rgb=(0.55, 0.42, 0.30), seed: int = 0
) -> GaussianSet:
    """The fallback background: the support's top slab as Gaussians (base frame)."""
    sup = scene.support
    box = trimesh.creation.box(extents=sup.size_m)
    box.apply_translation([sup.center_xy[0], sup.center_xy[1], sup.top_z - sup.size_m[2] / 2])
    return recolor(mesh_to_gaussians(box, spacing_m=spacing_m, seed=seed), rgb)


def camera_from(intrinsics: Intrinsics, world_from_camera: Array) -> Camera:
    return Camera(
        fx=intrinsics.fx,
        fy=intrinsics.fy,
        cx=intrinsics.cx,
        cy=intrinsics.cy,
        width=intrinsics.width,
        height=intrinsics.height,
        world_from_camera=np.asarray(world_from_camera, dtype=np.float64),
    )


@dataclass(frozen=True)
class SceneSplats:
    """What a frame is composed of: the static background (base frame), the robot rig and
    each object's Gaussians (object frame)."""

    background: GaussianSet
    rig: RobotRig
    objects: Mapping[str, GaussianSet]


class FrameComposer:
    """Poses the rig and objects per frame and renders the fixed and wrist cameras."""

    def __init__(
        self,
        splats: SceneSplats,
        robot: RobotConfig,
        cameras: Cameras,
        *,
        size: tuple[int, int] | None = None,
        backend: str = "auto",
        background_rgb: Sequence[float] = (0.0, 0.0, 0.0),
        near_m: float = 0.02,
        static_background: bool = False,
        images_only: bool = False,
    ) -> None:
        self.splats, self.robot, self.backend = splats, robot, backend
        # Pixels only (the render stage, the evaluator): `render`'s float32 vectorised blend.
        self.images_only = images_only
        # The fixed camera never moves and the background never changes: with
        # static_background, it is rendered once (first frame) and each frame renders only
        # the robot and objects over it (see `_front_over_background_uint8`).
        self.static_background = static_background
        self.depth_margin_m = DEPTH_MARGIN_M
        self._front_layer: tuple | None = None
        self._full: list[torch.Tensor] | None = None  # [background | robot + objects] rows
        self.kin = RobotKinematics(robot)
        self.background_rgb = tuple(background_rgb)
        self.near_m = near_m
        fixed = cameras.fixed
        self.front = camera_from(fixed.intrinsics, pose_matrix(*_pose(fixed.extrinsics)))
        self.wrist_intrinsics = cameras.wrist.intrinsics if cameras.wrist else None
        self.hand_eye = (
            pose_matrix(*_pose(cameras.wrist.hand_eye)) if cameras.wrist is not None else None
        )
        self.wrist_link = robot.wrist_camera_link or robot.ee_link
        if size is not None:
            self.front = self.front.scaled(*size)
        self.size = size

    def link_poses(self, q: Sequence[float], gripper_opening: float) -> dict[str, Array]:
        poses = self.kin.link_poses(
            torch.tensor([list(q)], dtype=torch.float64),
            torch.tensor([self.robot.gripper_positions(gripper_opening)], dtype=torch.float64),
        )
        return {name: t[0].numpy() for name, t in poses.items()}

    def compose(
        self,
        q: Sequence[float],
        gripper_opening: float,
        object_poses: Mapping[str, tuple[Sequence[float], Sequence[float]]],
        *,
        robot: bool = True,
        background: bool = True,
    ) -> tuple[GaussianSet, dict[str, Array]]:
        links = self.link_poses(q, gripper_opening)
        parts = []
        if background:
            parts.append(self.splats.background)
        if robot:
            parts.append(self.splats.rig.posed(links))
        for name, g in self.splats.objects.items():
            if name in object_poses:
                parts.append(transform_gaussians(g, pose_matrix(*object_poses[name])))
        return concat_gaussians(parts), links

    def wrist_camera(self, links: Mapping[str, Array]) -> Camera | None:
        if self.hand_eye is None or self.wrist_intrinsics is None:
            return None
        cam = camera_from(self.wrist_intrinsics, links[self.wrist_link] @ self.hand_eye)
        return cam.scaled(*self.size) if self.size is not None else cam

    def render_frame(
        self,
        q: Sequence[float],
        gripper_opening: float,
        object_poses: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
        """(front, wrist) uint8 (H, W, 3) images of one frame (wrist black when the
        manifest has no wrist camera)."""
        fg, links = self.compose(q, gripper_opening, object_poses, background=False)
        wrist_cam = self.wrist_camera(links)
        if self.static_background:
            front = self._front_over_background_uint8(fg)
        else:
            front = self._image(self._with_background(fg), self.front)
        if wrist_cam is None:
            return front, np.zeros_like(front)
        return front, self._image(self._with_background(fg), wrist_cam)

    def _with_background(self, fg: GaussianSet) -> GaussianSet:
        """concat_gaussians([background, fg]) (the same values in the same order), written
        into buffers that keep the background's rows from frame to frame: only the moving
        rows are copied per frame. The set is valid until the next call."""
        bg = self.splats.background
        degree = max(bg.sh_degree, fg.sh_degree)
        fg = fg if fg.sh_degree == degree else fg.with_sh_degree(degree)
        n_bg, n = len(bg), len(bg) + len(fg)
        if bg.dtype != fg.dtype or bg.device != fg.device:
            return concat_gaussians([bg, fg])
        if (
            self._full is None
            or self._full[0].shape[0] != n
            or self._full[4].shape[1] != fg.sh.shape[1]
        ):
            bgp = bg if bg.sh_degree == degree else bg.with_sh_degree(degree)
            self._full = [
                torch.empty((n, *t.shape[1:]), dtype=t.dtype, device=t.device)
                for t in bgp.tensors()
            ]
            for buf, t in zip(self._full, bgp.tensors(), strict=True):
                buf[:n_bg] = t
        for buf, t in zip(self._full, fg.tensors(), strict=True):
            buf[n_bg:] = t
        return GaussianSet(*self._full)

    def _front_over_background_uint8(self, fg: GaussianSet) -> npt.NDArray[np.uint8]:
        """The fixed camera's (H, W, 3) uint8 image: the robot and objects rendered alone,
        blended over the background rendered once. Per pixel, the moving Gaussians go in
        front of the background unless the background's expected depth is nearer than theirs
        by more than depth_margin_m (then behind it). Exact where every moving Gaussian of a
        pixel is in front of every background Gaussian of it (or behind all of them), up to
        float rounding and the transmittance cut-off; approximate where the two interleave in
        depth -- where an object or the robot's base rests on the support, and background
        Gaussians within the margin in front of the moving ones -- where one layer is put
        wholly in front of the other (tests/unit/renderer/test_compose.py bounds the
        difference to the full render). The blend runs in one compiled pass per frame
        (float64 per pixel, the arithmetic of the torch blend it replaced, which
        tests/unit/renderer/test_compose.py keeps as its reference; uint8 out)."""
        from services.renderer._numba_kernels import composite_over_background

        bg_rgb, bg_trans, bg_depth_cut, bg_own, colour = self._background_layer()
        out = self.render_view(fg, self.front, background=(0.0, 0.0, 0.0))
        image = np.empty((*bg_trans.shape, 3), np.uint8)
        composite_over_background(
            _np32(out.rgb), _np32(out.alpha), _np32(out.depth), bg_rgb.numpy(),
            bg_trans.numpy(), bg_own.numpy(), bg_depth_cut.numpy(), colour.numpy(), image,
        )  # fmt: skip
        return image

    def _background_layer(self) -> tuple[torch.Tensor, ...]:
        """The fixed camera's background layer, rendered on first use: (rgb, transmittance,
        depth + depth_margin_m, own light, colour behind)."""
        if self._front_layer is None:
            out = self.render_view(self.splats.background, self.front)
            bg_rgb, bg_trans = out.rgb.double(), 1.0 - out.alpha.double()
            colour = torch.tensor(self.background_rgb, dtype=torch.float64)
            # The background's own light without the colour behind it: the same every frame.
            bg_own = bg_rgb - bg_trans[..., None] * colour
            cut = (out.depth + self.depth_margin_m).float().contiguous()
            self._front_layer = tuple(
                t.contiguous() for t in (bg_rgb, bg_trans, cut, bg_own, colour)
            )
        return self._front_layer

    def _image(self, g: GaussianSet, camera: Camera) -> npt.NDArray[np.uint8]:
        return _to_uint8(self.render_view(g, camera).rgb)

    def render_view(
        self, g: GaussianSet, camera: Camera, *, background: Sequence[float] | None = None
    ):
        """Render g from camera, leaving out Gaussians nearer than near_m (a real wrist camera
        sees nothing of the gripper parts touching its lens, nor does pybullet's);
        background: the colour behind everything (default: the composer's)."""
        colour = self.background_rgb if background is None else background
        with torch.no_grad():
            return render(
                g,
                camera,
                backend=self.backend,
                background=colour,
                images_only=self.images_only,
                near_m=self.near_m,
            )


def _to_uint8(rgb: torch.Tensor) -> npt.NDArray[np.uint8]:
    if rgb.dtype == torch.float32 and rgb.is_contiguous() and rgb.device.type == "cpu":
        from services.renderer._numba_kernels import rgb_to_uint8

        out = np.empty(rgb.shape, np.uint8)
        rgb_to_uint8(rgb.numpy(), out)  # the expression below in one compiled pass
        return out
    return (rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def _np32(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().contiguous().numpy()


def _pose(pose: Pose) -> tuple[Sequence[float], Sequence[float]]:
    return pose.position, pose.orientation_wxyz


def fallback_scene_splats(
    scene: SceneDescription,
    robot: RobotConfig,
    *,
    link_spacing_m: float = 0.004,
    object_spacing_m: float = 0.004,
    support_spacing_m: float = 0.01,
    seed: int = 0,
) -> SceneSplats:
    """Splats from meshes alone (no reconstruction): support slab, URDF links, assets."""
    return SceneSplats(
        background=support_gaussians(scene, spacing_m=support_spacing_m, seed=seed),
        rig=robot_rig_from_meshes(robot, spacing_m=link_spacing_m, seed=seed),
        objects={
            o.name: object_gaussians(o, spacing_m=object_spacing_m, seed=seed + i)
            for i, o in enumerate(scene.objects)
        },
    )


__all__ = [
    "FrameComposer",
    "RobotRig",
    "SceneSplats",
    "camera_from",
    "fallback_scene_splats",
    "object_gaussians",
    "recolor",
    "robot_rig_from_meshes",
    "support_gaussians",
]
