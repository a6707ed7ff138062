"""Procedural textures for synthetic workspace captures: wood table tops, walls with posters,
floors, printed boxes and robot skins with seams, screws and decals. Pure numpy; every image
is an (H, W, 3) uint8 array drawn from an explicit numpy Generator.

Texture detail is band-limited to a few texels on purpose: TinyRenderer samples textures
without mipmaps, so single-texel speckle would alias differently in every view and give
SfM features that do not repeat across frames."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw

Rgb = npt.NDArray[np.uint8]


def fractal_noise(
    rng: np.random.Generator, shape: tuple[int, int], *, base_cells: int = 4, octaves: int = 5
) -> npt.NDArray[np.float64]:
    """Smooth value noise in [0, 1] of `shape` (H, W): octaves of bicubically upsampled random
    grids, the first with `base_cells` cells across, each next one twice as fine, half as strong."""
    h, w = shape
    out = np.zeros((h, w))
    total = 0.0
    for octave in range(octaves):
        cells = base_cells * 2**octave
        gh, gw = max(2, round(cells * h / max(h, w))), max(2, cells)
        grid = rng.random((gh, gw)).astype(np.float32)
        img = Image.fromarray(grid, mode="F").resize((w, h), Image.Resampling.BICUBIC)
        weight = 0.5**octave
        out += weight * np.asarray(img, dtype=np.float64)
        total += weight
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-9)


def _mix(color_a, color_b, t: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    a = np.asarray(color_a, dtype=np.float64)
    b = np.asarray(color_b, dtype=np.float64)
    return a + (b - a) * t[..., None]


def _to_rgb(img: npt.NDArray[np.float64]) -> Rgb:
    return np.clip(img, 0, 255).astype(np.uint8)


def wood_texture(rng: np.random.Generator, size: tuple[int, int] = (1024, 1024)) -> Rgb:
    """A planked wood top: grain rings bent by noise, plank-to-plank tint changes, dark seams,
    knots, and a few stains and printed marks (as on a real, used table). size = (H, W)."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    warp = fractal_noise(rng, size, base_cells=3, octaves=4)
    planks = int(rng.integers(5, 9))
    plank_w = w / planks
    plank_id = np.minimum((xx // plank_w).astype(int), planks - 1)
    offsets = rng.uniform(0, 50, planks)[plank_id]
    tints = rng.uniform(-22, 22, planks)[plank_id]
    rings = np.sin((yy / h * 18.0 + offsets + 6.0 * warp) * 2.0 * np.pi / 3.0)
    grain = 0.5 + 0.5 * rings
    streak = fractal_noise(rng, size, base_cells=16, octaves=3)
    fine_warp = fractal_noise(rng, size, base_cells=24, octaves=2)
    fine = 0.5 + 0.5 * np.sin((yy / 7.0 + 9.0 * fine_warp + offsets) * 2.0 * np.pi / 3.0)
    t = np.clip(0.4 * grain + 0.35 * streak + 0.25 * fine, 0, 1)
    img = _mix((196, 150, 104), (122, 80, 46), t) + tints[..., None]
    seam = np.abs(((xx + plank_w / 2) % plank_w) - plank_w / 2) < 2.5
    img[seam] *= 0.45
    pil = Image.fromarray(_to_rgb(img))
    draw = ImageDraw.Draw(pil)
    for _ in range(int(rng.integers(10, 16))):  # knots
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rx, ry = rng.uniform(6, 16), rng.uniform(10, 30)
        for k in range(3, 0, -1):
            shade = int(rng.integers(50, 90)) + 12 * k
            draw.ellipse(
                (cx - rx * k / 3, cy - ry * k / 3, cx + rx * k / 3, cy + ry * k / 3),
                fill=(shade + 30, shade, shade // 2),
            )
    _scatter_marks(rng, draw, w, h, count=int(rng.integers(30, 45)), alpha_dark=True)
    # Crumbs, scratches and pen dots: the small detail SfM matches between nearby views.
    _scatter_marks(
        rng, draw, w, h, count=int(rng.integers(220, 300)), muted=True, min_size=3, max_size=9
    )
    return np.asarray(pil)


def _scatter_marks(
    rng: np.random.Generator,
    draw: ImageDraw.ImageDraw,
    w: int,
    h: int,
    *,
    count: int,
    alpha_dark: bool = False,
    muted: bool = False,
    min_size: int = 8,
    max_size: int = 40,
) -> None:
    """Stains, tape, stickers and pen strokes: compact shapes of many colours and sizes
    (`muted`: greys and browns, like crumbs and scratches)."""
    for _ in range(count):
        kind = int(rng.integers(0, 5))
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        s = rng.uniform(min_size, max_size)
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        if muted:
            level = rng.uniform(20, 240)
            color = tuple(int(np.clip(level * f, 0, 255)) for f in (1.0, 0.85, 0.7))
        if alpha_dark and kind == 0:
            color = tuple(int(c) for c in rng.integers(40, 100, 3))
        if kind in (0, 1):
            draw.ellipse((cx - s, cy - s * 0.7, cx + s, cy + s * 0.7), fill=color)
        elif kind == 2:
            draw.rectangle(
                (cx - s, cy - s / 2, cx + s, cy + s / 2), fill=color, outline=(20, 20, 20)
            )
        elif kind == 3:
            pts = [(cx + rng.uniform(-s, s), cy + rng.uniform(-s, s)) for _ in range(4)]
            draw.line(pts, fill=color, width=int(rng.integers(2, 5)))
        else:
            draw.polygon([(cx, cy - s), (cx + s, cy + s), (cx - s, cy + s)], fill=color)


def poster(rng: np.random.Generator, size: tuple[int, int]) -> Rgb:
    """A printed poster (H, W): a gradient or noise background with bold shapes and a block of
    'text' lines, inside a dark frame."""
    h, w = size
    top, bottom = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    t = np.linspace(0, 1, h)[:, None] * np.ones((1, w))
    if rng.random() < 0.5:
        t = 0.6 * t + 0.4 * fractal_noise(rng, size, base_cells=3, octaves=3)
    pil = Image.fromarray(_to_rgb(_mix(top, bottom, t)))
    draw = ImageDraw.Draw(pil)
    for _ in range(int(rng.integers(3, 8))):
        x0, y0 = rng.uniform(0, w * 0.8), rng.uniform(0, h * 0.6)
        s = rng.uniform(0.08, 0.3) * min(w, h)
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        if rng.random() < 0.5:
            draw.ellipse((x0, y0, x0 + s, y0 + s), fill=color)
        else:
            draw.rectangle((x0, y0, x0 + s * 1.4, y0 + s * 0.8), fill=color)
    _text_block(rng, draw, int(w * 0.08), int(h * 0.7), int(w * 0.84), int(h * 0.25))
    frame = max(3, min(w, h) // 40)
    draw.rectangle((0, 0, w - 1, h - 1), outline=(25, 25, 25), width=frame)
    return np.asarray(pil)


def _text_block(
    rng: np.random.Generator, draw: ImageDraw.ImageDraw, x: int, y: int, w: int, h: int
) -> None:
    """Lines of word-like dark bars, the way print looks below legibility."""
    line_h = max(4, h // 6)
    color = tuple(int(c) for c in rng.integers(0, 70, 3))
    for row in range(max(1, h // line_h)):
        cx = x
        yy = y + row * line_h
        while cx < x + w:
            word = int(rng.uniform(0.05, 0.2) * w)
            draw.rectangle((cx, yy, min(cx + word, x + w), yy + line_h * 0.55), fill=color)
            cx += word + max(3, line_h // 2)


def wall_texture(rng: np.random.Generator, size: tuple[int, int] = (512, 1024)) -> Rgb:
    """Painted wall (H, W) with a skirting board, a few posters, a clock-like disc and sockets."""
    h, w = size
    base = rng.integers(150, 235, 3)
    noise = fractal_noise(rng, size, base_cells=6, octaves=4)
    img = _mix(base * 0.82, base, noise)
    img[int(h * 0.94) :] = rng.integers(40, 120, 3)
    pil = Image.fromarray(_to_rgb(img))
    for _ in range(int(rng.integers(3, 6))):
        ph = int(rng.uniform(0.25, 0.45) * h)
        pw = int(ph * rng.uniform(0.6, 1.5))
        x0 = int(rng.uniform(0, max(1, w - pw)))
        y0 = int(rng.uniform(0.1 * h, max(0.1 * h + 1, 0.7 * h - ph)))
        pil.paste(Image.fromarray(poster(rng, (ph, pw))), (x0, y0))
    draw = ImageDraw.Draw(pil)
    for _ in range(int(rng.integers(2, 5))):
        cx, cy = rng.uniform(0, w), rng.uniform(0.75 * h, 0.9 * h)
        draw.rectangle(
            (cx - 10, cy - 14, cx + 10, cy + 14), fill=(240, 240, 235), outline=(60,) * 3
        )
        draw.ellipse((cx - 4, cy - 6, cx + 4, cy + 2), fill=(30, 30, 30))
    cx, cy, r = rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.3) * h, rng.uniform(18, 32)
    draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=(250, 250, 250), outline=(20,) * 3, width=4)
    draw.line((cx, cy, cx + r * 0.7, cy - r * 0.2), fill=(10, 10, 10), width=3)
    return np.asarray(pil)


def floor_texture(rng: np.random.Generator, size: tuple[int, int] = (1024, 1024)) -> Rgb:
    """Floor tiles (H, W) with per-tile tint, grout lines, speckled wear and a rug."""
    h, w = size
    tiles = int(rng.integers(8, 14))
    yy, xx = np.mgrid[0:h, 0:w]
    tile = (yy * tiles // h) * tiles + (xx * tiles // w)
    tints = rng.uniform(-25, 25, tiles * tiles)[tile]
    base = rng.integers(110, 190, 3)
    noise = fractal_noise(rng, size, base_cells=12, octaves=4)
    img = _mix(base * 0.75, base * 1.1, noise) + tints[..., None]
    grout = ((yy * tiles) % h < tiles * 3) | ((xx * tiles) % w < tiles * 3)
    img[grout] = 60
    pil = Image.fromarray(_to_rgb(img))
    draw = ImageDraw.Draw(pil)
    x0, y0 = rng.uniform(0.1, 0.4) * w, rng.uniform(0.1, 0.4) * h
    rug = Image.fromarray(poster(rng, (int(0.3 * h), int(0.4 * w))))
    pil.paste(rug, (int(x0), int(y0)))
    _scatter_marks(rng, draw, w, h, count=60, min_size=6, max_size=24)
    return np.asarray(pil)


def printed_box_texture(rng: np.random.Generator, size: tuple[int, int] = (256, 256)) -> Rgb:
    """A product box or book cover (H, W): a colour field, a large logo, labels and text."""
    return poster(rng, size)


def robot_skin_texture(
    rng: np.random.Generator,
    size: tuple[int, int] = (512, 768),
    *,
    base_rgb: tuple[int, int, int] = (232, 232, 228),
) -> Rgb:
    """A robot link's surface (H, W) in a 2x3 atlas of tiles: painted base colour with faint
    mottling, panel seams, screw heads, warning and brand decals, cable marks and scuffs.
    The detail is what real arms carry (labels, bolts, wear) at a density that lets SfM find
    points on the arm, which a uniformly painted arm does not give."""
    h, w = size
    noise = fractal_noise(rng, size, base_cells=8, octaves=4)
    base = np.asarray(base_rgb, dtype=np.float64)
    img = _mix(base * 0.78, np.minimum(base * 1.03, 255), noise)
    pil = Image.fromarray(_to_rgb(img))
    draw = ImageDraw.Draw(pil)
    tile_h, tile_w = h // 2, w // 3
    for ty in range(2):
        for tx in range(3):
            _robot_tile(rng, draw, tx * tile_w, ty * tile_h, tile_w, tile_h)
    return np.asarray(pil)


def _robot_tile(
    rng: np.random.Generator, draw: ImageDraw.ImageDraw, x0: int, y0: int, w: int, h: int
) -> None:
    for _ in range(int(rng.integers(50, 70))):  # grime and paint wear, a few mm across
        cx, cy = x0 + rng.uniform(0, w), y0 + rng.uniform(0, h)
        r = rng.uniform(4, 9)
        shade = int(rng.choice([rng.integers(70, 140), rng.integers(180, 215)]))
        draw.ellipse(
            (cx - r, cy - r * rng.uniform(0.5, 1.0), cx + r, cy + r),
            fill=(shade, shade, int(shade * 0.96)),
        )
    seam = (70, 70, 72)
    for _ in range(int(rng.integers(2, 4))):  # panel seams
        if rng.random() < 0.5:
            y = y0 + rng.uniform(0.1, 0.9) * h
            draw.line((x0, y, x0 + w, y), fill=seam, width=3)
        else:
            x = x0 + rng.uniform(0.1, 0.9) * w
            draw.line((x, y0, x, y0 + h), fill=seam, width=3)
    for _ in range(int(rng.integers(8, 14))):  # screw heads
        cx, cy = x0 + rng.uniform(0.05, 0.95) * w, y0 + rng.uniform(0.05, 0.95) * h
        r = rng.uniform(5, 9)
        draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=(45, 45, 48))
        draw.ellipse((cx - r / 2.5, cy - r / 2.5, cx + r / 2.5, cy + r / 2.5), fill=(170, 170, 175))
    for _ in range(int(rng.integers(3, 6))):  # decals: brand strip, warning triangle, label
        kind = int(rng.choice(3, p=[0.5, 0.2, 0.3]))
        cx, cy = x0 + rng.uniform(0.15, 0.85) * w, y0 + rng.uniform(0.15, 0.85) * h
        s = rng.uniform(0.08, 0.16) * min(w, h)
        if kind == 0:
            color = tuple(int(c) for c in rng.integers(0, 200, 3))
            draw.rectangle((cx - 2.2 * s, cy - 0.5 * s, cx + 2.2 * s, cy + 0.5 * s), fill=color)
            _text_block(rng, draw, int(cx - 2 * s), int(cy - 0.3 * s), int(4 * s), int(0.6 * s))
        elif kind == 1:
            draw.polygon(
                [(cx, cy - s), (cx + s, cy + 0.8 * s), (cx - s, cy + 0.8 * s)],
                fill=(245, 200, 20),
                outline=(10, 10, 10),
            )
            draw.rectangle(
                (cx - 0.1 * s, cy - 0.4 * s, cx + 0.1 * s, cy + 0.35 * s), fill=(10,) * 3
            )
        else:
            draw.rectangle((cx - s, cy - s, cx + s, cy + s), fill=(250, 250, 250), outline=(0,) * 3)
            _text_block(rng, draw, int(cx - 0.8 * s), int(cy - 0.8 * s), int(1.6 * s), int(1.6 * s))
    for _ in range(int(rng.integers(3, 7))):  # scuffs and cable marks
        cx, cy = x0 + rng.uniform(0, w), y0 + rng.uniform(0, h)
        pts = [(cx + rng.uniform(-25, 25), cy + rng.uniform(-25, 25)) for _ in range(3)]
        shade = int(rng.integers(90, 160))
        draw.line(pts, fill=(shade, shade, shade + 5), width=int(rng.integers(2, 4)))


def brick_texture(rng: np.random.Generator, size: tuple[int, int] = (512, 1024)) -> Rgb:
    """A brick wall (H, W): running-bond courses of near-identical bricks in pale mortar. The
    pattern repeats every two courses and every brick length with only faint per-brick tint,
    the repetitive texture that lets SfM match a view to the wrong bricks."""
    h, w = size
    courses = int(rng.integers(14, 20))
    brick_h = h / courses
    brick_w = 2.1 * brick_h
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    row = np.floor(yy / brick_h).astype(int)
    shifted = xx + (row % 2) * brick_w / 2
    col = np.floor(shifted / brick_w).astype(int)
    base = rng.uniform(150, 175) * np.array([1.0, 0.52, 0.38])
    tint = rng.uniform(-6, 6, (courses + 1, int(w / brick_w) + 3))[row, col]
    noise = fractal_noise(rng, size, base_cells=24, octaves=2)
    img = base + (tint + 10.0 * (noise - 0.5))[..., None]
    mortar = int(max(2, brick_h * 0.12))
    joints = ((yy % brick_h) < mortar) | ((shifted % brick_w) < mortar)
    img[joints] = rng.uniform(185, 205) * np.array([1.0, 0.97, 0.92])
    return _to_rgb(img)


def tile_texture(
    rng: np.random.Generator, size: tuple[int, int] = (1024, 1024), *, tiles: int | None = None
) -> Rgb:
    """Glazed square tiles (H, W) with dark grout and one small printed motif repeated on every
    tile: a strictly periodic pattern (a kitchen wall or a tiled work top)."""
    h, w = size
    n = tiles or int(rng.integers(10, 16))
    cell = min(h, w) / n
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = (xx % cell) / cell, (yy % cell) / cell
    glaze = np.asarray(rng.integers(170, 240, 3), dtype=np.float64)
    ink = np.asarray(rng.integers(20, 120, 3), dtype=np.float64)
    img = np.broadcast_to(glaze, (h, w, 3)).copy()
    # The motif: a quarter ring in one corner and a dot in the middle, identical on every tile.
    ring = np.abs(np.hypot(u, v) - 0.45) < 0.06
    dot = np.hypot(u - 0.62, v - 0.62) < 0.1
    img[ring | dot] = ink
    grout = (u < 0.05) | (v < 0.05)
    img[grout] = 70
    return _to_rgb(img)


def plain_texture(rng: np.random.Generator, size: tuple[int, int] = (512, 512)) -> Rgb:
    """A near-uniform laminate (H, W): one colour with faint large-scale mottling, the low
    texture SfM finds few features on."""
    base = np.asarray(rng.integers(120, 210, 3), dtype=np.float64)
    noise = fractal_noise(rng, size, base_cells=3, octaves=2)
    return _to_rgb(_mix(base * 0.96, base, noise))
