"""Sphere approximation of a robot's links (for the batched collision cost of the particle
optimiser) and signed distances from spheres to oriented boxes, in torch. Meters, robot
base frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from services.core.robot import RobotConfig
from services.robots.link_meshes import robot_link_meshes

# Spheres per link grow with its size: about one per SPHERE_SPACING_M of its largest extent.
SPHERE_SPACING_M = 0.05
MAX_SPHERES_PER_LINK = 10


@dataclass(frozen=True)
class LinkSpheres:
    """Spheres fixed to robot links: link (S,) names, centres (S, 3) in the link frame,
    radii (S,), meters. Every surface point of a link's visual mesh lies inside one of its
    spheres (farthest-point centres, radius to the farthest assigned point)."""

    links: tuple[str, ...]
    centres: np.ndarray
    radii: np.ndarray

    def __len__(self) -> int:
        return len(self.links)

    def world_centres(self, link_poses: dict[str, torch.Tensor]) -> torch.Tensor:
        """Tensor[B, S, 3]: sphere centres in the base frame, given link_poses (link name ->
        Tensor[B, 4, 4], as RobotKinematics.link_poses returns). Spheres are stored grouped
        by link, so the output keeps their order."""
        out = []
        start = 0
        for link in dict.fromkeys(self.links):
            stop = start + self.links.count(link)
            pose = link_poses[link]
            local = torch.as_tensor(self.centres[start:stop], dtype=pose.dtype, device=pose.device)
            out.append(torch.einsum("bij,sj->bsi", pose[:, :3, :3], local) + pose[:, None, :3, 3])
            start = stop
        return torch.cat(out, dim=1)


def robot_link_spheres(config: RobotConfig, seed: int = 0) -> LinkSpheres:
    """Cover every link's visual meshes with spheres (deterministic from `seed`); cached per
    robot URDF. Links without visual meshes get none."""
    key = (str(config.urdf), seed)
    if key not in _SPHERE_CACHE:
        _SPHERE_CACHE[key] = _build_link_spheres(config, seed)
    return _SPHERE_CACHE[key]


_SPHERE_CACHE: dict[tuple[str, int], LinkSpheres] = {}


def _build_link_spheres(config: RobotConfig, seed: int) -> LinkSpheres:
    rng = np.random.default_rng(seed)
    per_link: dict[str, list[np.ndarray]] = {}
    for lm in robot_link_meshes(config):
        mesh = trimesh.load(lm.path, force="mesh", process=False)
        vertices = np.asarray(mesh.vertices, dtype=np.float64) * np.asarray(lm.scale)
        mesh = trimesh.Trimesh(vertices, mesh.faces, process=False)
        points, _ = trimesh.sample.sample_surface(mesh, 1500, seed=int(rng.integers(2**31)))
        points = np.vstack([points, vertices])
        points = points @ lm.link_T_visual[:3, :3].T + lm.link_T_visual[:3, 3]
        per_link.setdefault(lm.link, []).append(points)
    links: list[str] = []
    centres: list[np.ndarray] = []
    radii: list[float] = []
    for link, chunks in per_link.items():
        points = np.vstack(chunks)
        extent = float(np.max(points.max(0) - points.min(0)))
        k = int(np.clip(np.ceil(extent / SPHERE_SPACING_M), 1, MAX_SPHERES_PER_LINK))
        c, r = _cover_with_spheres(points, k)
        links += [link] * len(r)
        centres.append(c)
        radii += list(r)
    return LinkSpheres(tuple(links), np.vstack(centres), np.asarray(radii))


def _cover_with_spheres(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k centres by farthest-point sampling along the principal axis, refined by two Lloyd
    steps; each radius reaches the farthest point assigned to it."""
    mean = points.mean(0)
    axis = np.linalg.svd(points - mean, full_matrices=False)[2][0]
    proj = (points - mean) @ axis
    qs = np.linspace(0, 1, k + 2)[1:-1] if k > 1 else np.array([0.5])
    centres = mean + np.quantile(proj, qs)[:, None] * axis
    for _ in range(2):
        label = np.argmin(((points[:, None] - centres[None]) ** 2).sum(-1), axis=1)
        centres = np.array(
            [points[label == i].mean(0) if np.any(label == i) else centres[i] for i in range(k)]
        )
    label = np.argmin(((points[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    radii = np.zeros(k)
    for i in range(k):
        if np.any(label == i):
            radii[i] = np.linalg.norm(points[label == i] - centres[i], axis=1).max()
    keep = radii > 0
    return centres[keep], radii[keep]


@dataclass(frozen=True)
class Boxes:
    """O oriented boxes: world_from_box (O, 4, 4) and half_extents (O, 3), meters."""

    names: tuple[str, ...]
    world_from_box: np.ndarray
    half_extents: np.ndarray

    def __len__(self) -> int:
        return len(self.names)


def sphere_box_penetration(
    centres: torch.Tensor, radii: torch.Tensor, boxes: Boxes, margin_m: float = 0.0
) -> torch.Tensor:
    """Tensor[B, S, O]: how deep (meters, >= 0) each sphere (centres Tensor[B, S, 3], radii
    Tensor[S]) reaches into each box grown by margin_m; 0 when clear. Differentiable in the
    centres."""
    if len(boxes) == 0:
        return centres.new_zeros((*centres.shape[:2], 0))
    T = torch.as_tensor(boxes.world_from_box, dtype=centres.dtype, device=centres.device)
    h = torch.as_tensor(boxes.half_extents, dtype=centres.dtype, device=centres.device)
    rel = centres[:, :, None, :] - T[None, None, :, :3, 3]  # (B, S, O, 3)
    local = torch.einsum("bsoi,oij->bsoj", rel, T[:, :3, :3])  # R^T rel
    q = local.abs() - h[None, None]
    outside = torch.linalg.norm(q.clamp(min=0.0) + 1e-12, dim=-1)
    inside = q.max(dim=-1).values.clamp(max=0.0)
    sdf = outside + inside
    return (radii[None, :, None] + margin_m - sdf).clamp(min=0.0)


__all__ = ["Boxes", "LinkSpheres", "robot_link_spheres", "sphere_box_penetration"]
