"""Drawing a plan: textures of the street (in metres, looked up per pixel by ray casting), sprites of the objects
and street furniture (pasted as billboards, far to near), the ego vehicle's hood, a fixed sky.

Classes are textured (noise, tiles, windows, per-instance colours drawn from colour ranges that several classes
share), so a class is never just a pixel colour. Frames are rendered at ``supersample`` times the image size and
area-downsampled; labels take the centre sample. Labels are Cityscapes labelIds (not trainIds).
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from df3.data.cityscapes import LABEL_IDS
from df3.data.synthetic.config import SyntheticCityConfig
from df3.data.synthetic.geometry import (
    BILLBOARD,
    FACADE_SURFACE,
    GROUND,
    GROUND_HALF,
    HOOD,
    SKY,
    Camera,
    billboards,
    draw_order,
    ray_cast,
)
from df3.data.synthetic.plan import (
    CROSS_WIDTH,
    ROAD,
    SNIPPET_LENGTH,
    STREET_Z,
    Billboard,
    SnippetPlan,
    plan_of,
    streams,
)

LABEL = LABEL_IDS  # labelIds written to disk
TEXEL = 8  # street textures: texels per metre
SPRITE_TEXEL = 40  # sprites: texels per metre
VERGE = 2.4  # grass verges span ROAD + 0.25 .. ROAD + VERGE from the centre line, m
SHAFT = 0.8  # a pole's shaft, m
FACADE_TOP = 20.0  # facade textures span 0..20 m of height


def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth value noise in [0, 1] with features about `cell` px large."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    grid = rng.random((gh, gw), dtype=np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1)


# Shared colour ranges: greys appear on roads, buildings, vehicles, poles; reds on bricks, cars, clothes, signs.
_COLOUR_POOL = {
    "grey": ((90, 90, 90), (185, 185, 185)),
    "dark": ((25, 25, 30), (70, 70, 80)),
    "white": ((200, 200, 200), (245, 245, 240)),
    "red": ((130, 30, 25), (200, 70, 60)),
    "beige": ((170, 150, 110), (225, 205, 160)),
    "blue": ((30, 60, 120), (90, 120, 190)),
    "green": ((50, 90, 40), (110, 150, 80)),
    "yellow": ((190, 160, 30), (240, 210, 80)),
}


def _colour(rng: np.random.Generator, *names: str) -> np.ndarray:
    """A colour from one of the named ranges: one brightness along the range plus a small per-instance tint."""
    lo, hi = (np.array(c, np.float32) for c in _COLOUR_POOL[names[int(rng.integers(len(names)))]])
    tint = rng.uniform(-8, 8, 3).astype(np.float32)
    return np.clip(lo + rng.uniform() * (hi - lo) + tint, 0, 255).astype(np.float32)


def _c(colour) -> tuple[float, float, float]:
    return tuple(float(v) for v in colour)


def _m(metres: float) -> int:
    return int(round(metres * TEXEL))


# ---------------------------------------------------------------------------------------------------------
# Street textures: ground (x across, z along) and one facade per side (z along, y up)
# ---------------------------------------------------------------------------------------------------------
def _ground_texture(rng: np.random.Generator, plan: SnippetPlan) -> tuple[np.ndarray, np.ndarray]:
    # -> rgb [Z texels, X texels, 3] float32, labelIds uint8; row = (z - STREET_Z[0]) * TEXEL,
    #    col = (x + GROUND_HALF) * TEXEL
    nz, nx = _m(STREET_Z[1] - STREET_Z[0]), _m(2 * GROUND_HALF)
    xs = (np.arange(nx) + 0.5) / TEXEL - GROUND_HALF
    zs = (np.arange(nz) + 0.5) / TEXEL + STREET_Z[0]
    cross = np.zeros(nz, bool)
    for z in plan.street.crossings:
        cross |= (zs >= z) & (zs < z + CROSS_WIDTH)
    road = (np.abs(xs)[None, :] < ROAD) | cross[:, None]  # [Z, X]
    rgb = np.zeros((nz, nx, 3), np.float32)
    lab = np.where(road, LABEL["road"], LABEL["sidewalk"]).astype(np.uint8)
    asphalt = _colour(rng, "grey", "dark") * 0.75 + 15
    rgb[road] = asphalt * (1 + 0.25 * (_noise(rng, nz, nx, 10.0)[road] - 0.5))[..., None]
    side = _colour(rng, "grey", "beige", "red")
    rgb[~road] = side
    grout = ((np.abs(xs) - ROAD) % 1.5 < 1 / TEXEL)[None, :] | ((zs % rng.uniform(1.0, 1.6)) < 1 / TEXEL)[:, None]
    rgb[~road & grout] = side * 0.75
    kerb = ((np.abs(xs) >= ROAD) & (np.abs(xs) < ROAD + 0.25))[None, :] & ~cross[:, None]
    rgb[kerb] = side * 1.15 + 10
    for s in (-1, 1):  # grass verges between the kerb and the sidewalk
        for z0, z1 in plan.street.verges[s]:
            rows = (zs >= z0) & (zs < z1) & ~cross
            cols = (s * xs >= ROAD + 0.25) & (s * xs < ROAD + VERGE)
            lab[np.ix_(rows, cols)] = LABEL["terrain"]
            rgb[np.ix_(rows, cols)] = _colour(rng, "green") * 1.1
    dash, period = rng.uniform(2.5, 3.5), rng.uniform(8, 10)
    centre = (np.abs(xs) < 0.09)[None, :] & ((zs % period) < dash)[:, None] & ~cross[:, None]
    edges = (np.minimum(np.abs(xs + ROAD - 0.3), np.abs(xs - ROAD + 0.3)) < 0.08)[None, :] & ~cross[:, None]
    zebra = np.zeros(nz, bool)
    for z in plan.street.crossings:  # a crosswalk before each cross street
        zebra |= (zs >= z - 3.0) & (zs < z - 0.5)
    stripes = zebra[:, None] & ((np.abs(xs) < ROAD) & ((xs % 1.0) < 0.5))[None, :]
    rgb[centre | edges | stripes] = (220, 220, 210)
    return _texture(rgb, lab, rng), lab


def _facade_texture(rng: np.random.Generator, segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # -> rgb [Y texels, Z texels, 3], labelIds; row 0 = FACADE_TOP m, col = (z - STREET_Z[0]) * TEXEL
    ny, nz = _m(FACADE_TOP), _m(STREET_Z[1] - STREET_Z[0])
    rgb = np.zeros((ny, nz, 3), np.float32)
    lab = np.full((ny, nz), LABEL["sky"], np.uint8)

    def row(y: float) -> int:
        return int(np.clip(_m(FACADE_TOP - y), 0, ny))

    for z0, z1, kind, height in segments:
        c0, c1 = max(0, _m(z0 - STREET_Z[0])), min(nz, _m(z1 - STREET_Z[0]))
        if c1 <= c0:
            continue
        top = row(height)
        if kind == 2:  # a cross street: no facade
            continue
        if kind == 1:  # trees and hedges
            lab[top:, c0:c1] = LABEL["vegetation"]
            green = _colour(rng, "green")
            rgb[top:, c0:c1] = green * (0.6 + 0.8 * _noise(rng, ny - top, c1 - c0, 6.0))[..., None]
            continue
        lab[top:, c0:c1] = LABEL["building"]
        wall = _colour(rng, "grey", "beige", "red", "white", "blue")
        rgb[top:, c0:c1] = wall
        glass = _colour(rng, "dark", "blue")
        ww, wh = rng.uniform(0.9, 1.4), rng.uniform(1.1, 1.6)
        pitch, floor = rng.uniform(2.2, 3.4), rng.uniform(2.8, 3.4)
        for y in np.arange(floor + 0.9, height - wh - 0.3, floor):
            for z in np.arange(z0 + 0.8, z1 - ww - 0.5, pitch):
                lit = rng.random() < 0.15
                colour = _colour(rng, "yellow") if lit else glass * rng.uniform(0.8, 1.2)
                a, b = _m(z - STREET_Z[0]), _m(z + ww - STREET_Z[0])
                rgb[row(y + wh) : row(y), max(a, 0) : max(b, 0)] = colour
        door = rng.uniform(z0 + 1, max(z0 + 1.5, z1 - 2.5))
        a, b = _m(door - STREET_Z[0]), _m(door + 1.2 - STREET_Z[0])
        rgb[row(2.3) :, max(a, 0) : max(b, 0)] = wall * 0.5
        rgb[top : top + 2, c0:c1] = wall * 0.7  # cornice
        rgb[:, c0 : c0 + 1] = wall * 0.8  # a seam between buildings
    return _texture(rgb, lab, rng), lab


# Texture strength per labelId: (low-frequency multiplicative, per-texel additive std).
_TEXTURE = {LABEL["road"]: (0.2, 6.0), LABEL["sidewalk"]: (0.15, 5.0), LABEL["building"]: (0.2, 4.0),
            LABEL["vegetation"]: (0.5, 12.0), LABEL["terrain"]: (0.4, 9.0), LABEL["sky"]: (0.0, 0.0)}  # fmt: skip


def _texture(rgb: np.ndarray, lab: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-class procedural texture on flat-coloured regions: low-frequency shading and grain."""
    h, w = lab.shape
    low = _noise(rng, h, w, 6.0) - 0.5
    grain = rng.standard_normal((h, w), dtype=np.float32)
    mul, add = np.zeros(256, np.float32), np.full(256, 3.0, np.float32)
    for label_id, (m, a) in _TEXTURE.items():
        mul[label_id], add[label_id] = m, a
    return rgb * (1.0 + mul[lab] * low)[..., None] + (add[lab] * grain)[..., None]


def _sky(rng: np.random.Generator, H: int, W: int) -> np.ndarray:
    """Sky at infinity (it does not move): a vertical gradient with clouds."""
    top, horizon = _colour(rng, "blue") * 0.9, np.array([200, 215, 235], np.float32) * rng.uniform(0.85, 1.05)
    a = np.linspace(0, 1, H, dtype=np.float32)[:, None, None]
    sky = np.broadcast_to(top * (1 - a) + horizon * a, (H, W, 3)).copy()
    clouds = np.clip((_noise(rng, H, W, W / 6) - 0.55) * 3.0, 0, 1)[..., None]
    return sky * (1 - clouds) + 240.0 * clouds


# ---------------------------------------------------------------------------------------------------------
# Sprites: [h, w, 4] float32 (RGB and labelId, 0 = transparent), drawn at SPRITE_TEXEL texels per metre
# ---------------------------------------------------------------------------------------------------------
def _blank(obj: Billboard) -> tuple[np.ndarray, np.ndarray]:
    w, h = max(2, round(obj.width * SPRITE_TEXEL)), max(2, round(obj.height * SPRITE_TEXEL))
    return np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.uint8)


def _draw(rgb, lab, shape: str, label_id: int, colour, *geometry, thickness: int | None = None) -> None:
    """Draw one cv2 primitive into both the image and the label map."""
    extra = () if thickness is None else (int(thickness),)
    getattr(cv2, shape)(rgb, *geometry, _c(colour), *extra)
    getattr(cv2, shape)(lab, *geometry, int(label_id), *extra)


def _box(rgb, lab, label_id, colour, x0, y0, x1, y1) -> None:
    _draw(rgb, lab, "rectangle", label_id, colour, (round(x0), round(y0)), (round(x1), round(y1)), thickness=-1)


def _sprite_vehicle(obj: Billboard, rng: np.random.Generator) -> np.ndarray:
    """A car, truck or bus seen from behind (or, oncoming, from the front; crossing, from the side)."""
    if obj.facing == "side":
        return _sprite_vehicle_side(obj, rng)
    rgb, lab = _blank(obj)
    h, w = lab.shape
    label_id = LABEL[obj.kind]
    glass = _colour(rng, "dark", "blue")
    wheel = 0.16 * h
    if obj.kind == "car":
        body = _colour(rng, "grey", "white", "red", "blue", "dark", "yellow", "green")
        _box(rgb, lab, label_id, body, 0, 0.45 * h, w - 1, h - 1 - 0.5 * wheel)
        cabin = np.array([[0.08 * w, 0.46 * h], [0.2 * w, 0.05 * h], [0.8 * w, 0.05 * h], [0.92 * w, 0.46 * h]])
        _draw(rgb, lab, "fillPoly", label_id, body, [cabin.round().astype(np.int32)])
        pane = np.array([[0.15 * w, 0.43 * h], [0.25 * w, 0.12 * h], [0.75 * w, 0.12 * h], [0.85 * w, 0.43 * h]])
        cv2.fillPoly(rgb, [pane.round().astype(np.int32)], _c(glass))
    else:
        body = _colour(rng, "white", "grey", "red", "blue", "yellow")
        _box(rgb, lab, label_id, body, 0, 0, w - 1, h - 1 - 0.5 * wheel)
        if obj.kind == "bus" or obj.facing == "front":
            cv2.rectangle(rgb, (round(0.08 * w), round(0.1 * h)), (round(0.92 * w), round(0.45 * h)), _c(glass), -1)
        else:  # a truck's cargo doors
            cv2.line(rgb, (w // 2, round(0.05 * h)), (w // 2, round(0.8 * h)), _c(body * 0.6), 2)
    lights = (235, 235, 200) if obj.facing == "front" else (210, 30, 25)
    for x in (0.04 * w, 0.8 * w):
        cv2.rectangle(rgb, (round(x), round(0.58 * h)), (round(x + 0.15 * w), round(0.68 * h)), lights, -1)
    cv2.rectangle(rgb, (round(0.38 * w), round(0.72 * h)), (round(0.62 * w), round(0.82 * h)), (225, 225, 215), -1)
    for x in (0.06 * w, 0.78 * w):  # the wheels under the body
        _box(rgb, lab, label_id, (20, 20, 20), x, h - 1 - wheel, x + 0.16 * w, h - 1)
    rgb = rgb * (1 + 0.15 * (_noise(rng, h, w, 8.0) - 0.5))[..., None]
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprite_vehicle_side(obj: Billboard, rng: np.random.Generator) -> np.ndarray:
    """A side view facing +x (flipped when it drives to -x)."""
    rgb, lab = _blank(obj)
    h, w = lab.shape
    label_id = LABEL[obj.kind]
    r = max(2, round(0.17 * h))
    glass = _colour(rng, "dark", "blue")
    body = _colour(rng, "grey", "white", "red", "blue", "dark", "yellow", "green")
    if obj.kind == "car":
        y_body = 0.42 * h
        _box(rgb, lab, label_id, body, 0, y_body, w - 1, h - 1 - r // 2)
        cabin = np.array([[0.18 * w, y_body], [0.32 * w, 0.04 * h], [0.70 * w, 0.04 * h], [0.86 * w, y_body]])
        _draw(rgb, lab, "fillPoly", label_id, body, [cabin.round().astype(np.int32)])
        inner = np.array([[0.25 * w, y_body - 1], [0.35 * w, 0.14 * h], [0.67 * w, 0.14 * h], [0.78 * w, y_body - 1]])
        cv2.fillPoly(rgb, [inner.round().astype(np.int32)], _c(glass))
        wheels = (0.2 * w, 0.8 * w)
    else:  # truck and bus: a box with windows along its side (a truck: a cab at the front)
        _box(rgb, lab, label_id, body, 0, 0.04 * h, w - 1, h - 1 - r)
        n = int(rng.integers(4, 8))
        for k in range(n if obj.kind == "bus" else 1):
            x0 = (k + 0.15) * w / n if obj.kind == "bus" else 0.82 * w
            cv2.rectangle(rgb, (round(x0), round(0.15 * h)), (round(x0 + 0.6 * w / n), round(0.5 * h)), _c(glass), -1)
        wheels = (0.15 * w, 0.3 * w, 0.85 * w) if obj.kind == "truck" else (0.17 * w, 0.8 * w)
    for cx in wheels:
        _draw(rgb, lab, "circle", label_id, (25, 25, 25), (round(cx), h - 1 - r), r, thickness=-1)
    rgb = rgb * (1 + 0.15 * (_noise(rng, h, w, 8.0) - 0.5))[..., None]
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprite_person(obj: Billboard, rng: np.random.Generator, label_id: int, pose: int, legs: bool = True):
    """A pedestrian (or the upper part of a rider); `pose` animates the legs."""
    rgb, lab = _blank(obj)
    h, w = lab.shape
    skin = rng.uniform((120, 80, 60), (235, 195, 165)).astype(np.float32)
    shirt, trousers = _colour(rng, *_COLOUR_POOL), _colour(rng, "dark", "blue", "grey", "beige")
    head = max(2, round(0.07 * h))
    cx = w // 2
    _draw(rgb, lab, "circle", label_id, skin, (cx, head + 1), head, thickness=-1)
    hip = round(0.55 * h) if legs else h - 1
    _box(rgb, lab, label_id, shirt, cx - 0.4 * w, 2 * head + 1, cx + 0.4 * w, hip)
    if legs:
        spread = (0.0, 0.15, 0.3, 0.15)[pose] * w
        for sign in (-1, 1):
            _draw(rgb, lab, "line", label_id, trousers, (cx + sign * round(0.15 * w), hip),
                  (round(cx + sign * (0.15 * w + spread)), h - 1), thickness=max(2, round(0.25 * w)))  # fmt: skip
    rgb = rgb + rng.normal(0, 3, (h, w, 1))
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprite_cyclist(obj: Billboard, rng: np.random.Generator) -> np.ndarray:
    """A rider (label rider) on a bicycle (label bicycle), from behind or the front."""
    rgb, lab = _blank(obj)
    h, w = lab.shape
    bike = round(0.45 * h)
    frame = _colour(rng, "dark", "red", "blue", "grey")
    cx = w // 2
    _draw(rgb, lab, "line", LABEL["bicycle"], (30, 30, 30), (cx, h - bike), (cx, h - 1),
          thickness=max(3, round(0.3 * w)))
    _draw(rgb, lab, "line", LABEL["bicycle"], frame, (round(0.1 * w), h - bike), (round(0.9 * w), h - bike),
          thickness=max(2, round(0.1 * h)))  # fmt: skip
    upper = Billboard("rider", obj.width, obj.height * 0.6, obj.x, obj.z)
    body = _sprite_person(upper, rng, LABEL["rider"], 0, legs=False)
    bh = min(body.shape[0], h - bike + 4)
    mask = body[:bh, :, 3] > 0
    rgb[:bh][mask], lab[:bh][mask] = body[:bh, :, :3][mask], LABEL["rider"]
    for sign in (-1, 1):  # legs to the pedals
        _draw(rgb, lab, "line", LABEL["rider"], _colour(rng, "dark", "blue"), (cx + sign * round(0.2 * w), bh - 2),
              (cx + sign * round(0.15 * w), h - round(0.2 * bike)), thickness=max(2, round(0.15 * w)))  # fmt: skip
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprite_pole(obj: Billboard, rng: np.random.Generator) -> np.ndarray:
    """A pole (label pole), its top carrying a traffic sign or a traffic light (their own labels)."""
    rgb, lab = _blank(obj)
    h, w = lab.shape
    grey = _colour(rng, "grey")
    shaft = min(w, round(SHAFT * SPRITE_TEXEL))
    _box(rgb, lab, LABEL["pole"], grey, w // 2 - shaft // 2, 0, w // 2 + shaft // 2, h - 1)
    if obj.attachment == "sign":
        colour = _colour(rng, "red", "blue", "yellow", "white")
        if rng.random() < 0.5:
            _draw(rgb, lab, "circle", LABEL["traffic sign"], colour, (w // 2, w // 2), w // 2 - 1, thickness=-1)
        else:
            _box(rgb, lab, LABEL["traffic sign"], colour, 0, 0, w - 1, w - 1)
    elif obj.attachment == "light":
        bw, bh = round(0.7 * w), round(1.0 * SPRITE_TEXEL)
        _box(rgb, lab, LABEL["traffic light"], (30, 30, 30), w // 2 - bw // 2, 0, w // 2 + bw // 2, bh)
        on = int(rng.integers(3))
        for k, colour in enumerate(((230, 40, 30), (240, 190, 30), (40, 210, 70))):
            cv2.circle(rgb, (w // 2, round((k + 0.5) * bh / 3)), max(1, bw // 3),
                       colour if k == on else (60, 60, 50), -1)
    return np.dstack([rgb + rng.normal(0, 2, (h, w, 1)), lab.astype(np.float32)])


def _sprite_tree(obj: Billboard, rng: np.random.Generator) -> np.ndarray:
    """Trunk and a crown of blobs, both "vegetation" as in Cityscapes."""
    rgb, lab = _blank(obj)
    h, w = lab.shape
    trunk = max(3, round(0.35 * SPRITE_TEXEL))
    _box(rgb, lab, LABEL["vegetation"], (90, 65, 40), w // 2 - trunk // 2, 0.4 * h, w // 2 + trunk // 2, h - 1)
    green = _colour(rng, "green")
    for _ in range(int(rng.integers(4, 7))):
        cx, cy = w // 2 + round(rng.uniform(-0.25, 0.25) * w), round(rng.uniform(0.18, 0.35) * h)
        r = round(rng.uniform(0.22, 0.3) * w)
        _draw(rgb, lab, "circle", LABEL["vegetation"], green * rng.uniform(0.8, 1.2), (cx, cy), r, thickness=-1)
    rgb = rgb * (0.7 + 0.6 * _noise(rng, h, w, 10.0))[..., None]
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprites(obj: Billboard, rng: np.random.Generator) -> list[np.ndarray]:
    """The sprite(s) of one billboard; a pedestrian has four leg poses."""
    if obj.kind == "person":
        look = int(rng.integers(2**32))  # one person, four poses
        return [_sprite_person(obj, np.random.default_rng(look), LABEL["person"], p) for p in range(4)]
    draw = {"rider": _sprite_cyclist, "pole": _sprite_pole, "tree": _sprite_tree}.get(obj.kind, _sprite_vehicle)
    return [draw(obj, rng)]


# ---------------------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------------------
class SnippetRenderer:
    """Everything drawn once per snippet (textures, sky, sprites); ``frame(t)`` composes one frame."""

    def __init__(self, cfg: SyntheticCityConfig, plan: SnippetPlan, rng: np.random.Generator):
        self.cfg, self.plan, self.scale = cfg, plan, cfg.supersample
        self.cam = Camera.of(cfg, self.scale)
        self.ground = _ground_texture(rng, plan)
        self.facades = {s: _facade_texture(rng, plan.street.segments[s]) for s in (-1, 1)}
        self.sky = _sky(rng, *self.cam.size)
        self.sprites = [_sprites(obj, rng) for obj in billboards(plan)]
        self.hood = _colour(rng, "dark", "grey", "blue") * 0.6
        self.light = rng.uniform(0.85, 1.1)
        self.noise = rng

    def frame(self, t: int) -> dict[str, np.ndarray]:
        """-> rgb uint8 [H, W, 3], labelIds uint8 [H, W], and the geometry at the written size: surface, z-depth
        (m; inf on the sky, the road's under the hood), billboard index and facade side per pixel (what
        df3.data.synthetic.geometry.true_flow and surface_normals read)."""
        cam, plan = self.cam, self.plan
        g = ray_cast(cam, plan, t)
        H, W = cam.size
        rgb, lab = np.zeros((H, W, 3), np.float32), np.full((H, W), LABEL["sky"], np.uint8)
        ground, facade = g["surface"] == GROUND, g["surface"] == FACADE_SURFACE
        z_col = ((g["z"] - STREET_Z[0]) * TEXEL).astype(np.float32)
        self._lookup(rgb, lab, ground, self.ground, ((g["x"] + GROUND_HALF) * TEXEL).astype(np.float32), z_col)
        for s in (-1, 1):
            self._lookup(rgb, lab, facade & (g["side"] == s), self.facades[s], z_col,
                         ((FACADE_TOP - g["y"]) * TEXEL).astype(np.float32))  # fmt: skip
        sky = g["surface"] == SKY
        rgb[sky] = self.sky[sky]
        billboard = np.full((H, W), -1, np.int32)
        things = billboards(plan)
        for i, (left, top, right, bottom, d) in draw_order(cam, plan, t):
            obj, poses = things[i], self.sprites[i]
            pose = poses[int(abs(obj.x[t] + obj.z[t]) / 0.4) % len(poses)]  # legs move as the person walks
            if obj.facing == "side" and obj.x[-1] < obj.x[0]:
                pose = pose[:, ::-1]
            drawn = self._paste(rgb, lab, pose, left, top, right, bottom)
            if drawn is not None:
                g["surface"][drawn], g["depth"][drawn], billboard[drawn] = BILLBOARD, d, i
        rows = slice(cam.hood_row, None)
        rgb[rows], lab[rows], g["surface"][rows] = self.hood, LABEL["ego vehicle"], HOOD
        rgb[rows] *= np.linspace(1.3, 0.8, H - cam.hood_row, dtype=np.float32)[:, None, None]
        s = self.scale
        small = cv2.resize(rgb, (W // s, H // s), interpolation=cv2.INTER_AREA) if s > 1 else rgb
        small = small * self.light + self.noise.normal(0, 1.5, small.shape[:2] + (1,))
        c = s // 2
        return {"rgb": np.clip(small, 0, 255).astype(np.uint8), "label": lab[c::s, c::s].copy(),
                "surface": g["surface"][c::s, c::s].copy(), "depth": g["depth"][c::s, c::s].copy(),
                "billboard": billboard[c::s, c::s].copy(), "side": g["side"][c::s, c::s].copy()}

    @staticmethod
    def _lookup(rgb, lab, where, texture, map_x, map_y) -> None:
        if not where.any():
            return
        colours, labels = texture
        rgb[where] = cv2.remap(colours, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[where]
        lab[where] = cv2.remap(labels, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)[where]

    @staticmethod
    def _paste(rgb, lab, sprite, left, top, right, bottom) -> np.ndarray | None:
        """Draw a sprite scaled to its box over the frame, clipped; -> the [H, W] mask of drawn pixels or None."""
        H, W = lab.shape
        x0, y0 = int(round(left)), int(round(top))
        w, h = max(1, int(round(right)) - x0), max(1, int(round(bottom)) - y0)
        if w * h > 4 * H * W:  # far larger than the frame: crop the sprite before scaling
            return SnippetRenderer._paste_cropped(rgb, lab, sprite, left, top, right, bottom)
        interp = cv2.INTER_AREA if w < sprite.shape[1] else cv2.INTER_LINEAR
        colour = cv2.resize(sprite[..., :3], (w, h), interpolation=interp)
        label = cv2.resize(sprite[..., 3], (w, h), interpolation=cv2.INTER_NEAREST)
        c0, c1, r0, r1 = max(x0, 0), min(x0 + w, W), max(y0, 0), min(y0 + h, H)
        if c0 >= c1 or r0 >= r1:
            return None
        part = label[r0 - y0 : r1 - y0, c0 - x0 : c1 - x0] > 0
        mask = np.zeros((H, W), bool)
        mask[r0:r1, c0:c1] = part
        rgb[r0:r1, c0:c1][part] = colour[r0 - y0 : r1 - y0, c0 - x0 : c1 - x0][part]
        lab[r0:r1, c0:c1][part] = label[r0 - y0 : r1 - y0, c0 - x0 : c1 - x0][part].astype(np.uint8)
        return mask

    @staticmethod
    def _paste_cropped(rgb, lab, sprite, left, top, right, bottom):
        H, W = lab.shape
        sh, sw = sprite.shape[:2]
        sx, sy = sw / (right - left), sh / (bottom - top)  # sprite texels per pixel
        c0, c1 = max(0.0, left), min(float(W), right)
        r0, r1 = max(0.0, top), min(float(H), bottom)
        if c0 >= c1 or r0 >= r1:
            return None
        a, b = int((c0 - left) * sx), int(np.ceil((c1 - left) * sx))
        e, f = int((r0 - top) * sy), int(np.ceil((r1 - top) * sy))
        crop = sprite[e:f, a:b]
        nl, nt = left + a / sx, top + e / sy
        return SnippetRenderer._paste(rgb, lab, crop, nl, nt, nl + crop.shape[1] / sx, nt + crop.shape[0] / sy)


def renderer_of(cfg: SyntheticCityConfig, split: str, index: int,
                ego_speed: np.ndarray | None = None) -> SnippetRenderer:
    """The renderer of one snippet; ``ego_speed`` drives the same street among the same objects another way."""
    return SnippetRenderer(cfg, plan_of(cfg, split, index, ego_speed), streams(cfg, split, index)["textures"])


def render_snippet(cfg: SyntheticCityConfig, split: str, index: int,
                   ego_speed: np.ndarray | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """The 30 frames of one snippet as (RGB uint8 [H, W, 3], labelIds uint8 [H, W])."""
    r = renderer_of(cfg, split, index, ego_speed)
    for t in range(SNIPPET_LENGTH):
        f = r.frame(t)
        yield f["rgb"], f["label"]
