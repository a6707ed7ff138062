"""Writes the demo's synthetic workspace capture (a seeded, textured scene filmed by a moving
camera) so `make demo` needs no download. Deterministic: the same file every time."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.factories.video import make_video


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "build/demo/capture.mp4")
    out.parent.mkdir(parents=True, exist_ok=True)
    make_video(out, frames=240, size=(640, 480), fps=30, seed=7, blur_frames=range(100, 108))
    print(f"capture: {out} ({out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)


if __name__ == "__main__":
    main()
