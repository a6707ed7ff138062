"""Convex collision pieces of the visual mesh, computed in a child process: CoACD (through
services.assets.convex) and open3d in one process abort with std::bad_cast here, and the
reconstruction already imported open3d. `python -m services.reconstruction.objects.collision
MESH OUT_DIR` is the child."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from services.core.errors import StageError


def collision_pieces(mesh_path: Path, out_dir: Path, *, timeout_s: float = 300.0) -> list[Path]:
    """out_dir/piece_NNN.obj, one convex hull each, for the mesh at mesh_path (meters).
    Raises StageError when the child fails or runs past timeout_s."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("piece_*.obj"):
        old.unlink()
    cmd = [
        sys.executable,
        "-m",
        "services.reconstruction.objects.collision",
        str(mesh_path),
        str(out_dir),
    ]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired as exc:
        raise StageError(f"convex decomposition ran past {timeout_s:.0f} s") from exc
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        raise StageError(f"convex decomposition failed: {' | '.join(tail)}")
    return sorted(out_dir.glob("piece_*.obj"))


def _main(mesh_path: str, out_dir: str) -> None:
    import trimesh

    from services.assets.convex import convex_pieces

    mesh = trimesh.load(mesh_path, force="mesh")
    for i, vertices in enumerate(convex_pieces(mesh)):
        hull = trimesh.convex.convex_hull(vertices)
        hull.export(Path(out_dir) / f"piece_{i:03d}.obj")


if __name__ == "__main__":
    _main(*sys.argv[1:3])
