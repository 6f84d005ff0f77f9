"""A synthetic moving-city world written in the Cityscapes layout, so the real reader and the whole pipeline
run on machines without Cityscapes.

The world is made so that forecasting matters: the camera drives along a street (the background scrolls with
an ego speed that varies smoothly within a snippet), and cars, trucks, buses, pedestrians and cyclists move
with their own velocities in both directions, enter and leave the view and occlude each other (far to near).
Many objects move more than four 16-px patches between context frames (stride 3), so large
cross-correlation radii can matter. Classes are textured (noise, tiles, windows, per-instance colours drawn
from colour ranges that several classes share), so a class is never just a pixel colour.

Labels are Cityscapes labelIds (not trainIds), so the reader's mapping is exercised. Output is deterministic
(one numpy Generator per snippet from (seed, split, index); PNGs with a fixed compression level) and safe: the
tree is built in `<root>.tmp-<pid>` with its completion marker `df3_synthetic.json` and renamed into place.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np

from df3.data.cityscapes import LABEL_IDS, DatasetError, frame_name, label_name

log = logging.getLogger(__name__)

MARKER = "df3_synthetic.json"
FORMAT_VERSION = 1
SNIPPET_LENGTH = 30
ANNOTATED_INDEX = 19  # the 20th frame of a snippet is annotated, as in Cityscapes
OBJECT_CLASSES = ("car", "truck", "bus", "person", "rider")  # "rider" = a cyclist: rider on a bicycle

L = LABEL_IDS  # labelIds written to disk


@dataclass
class SyntheticCityConfig:
    """Everything that decides the bytes of a synthetic world; two worlds with equal configs are identical.

    Sizes and speeds are in pixels (per frame) at `image_size`; object sizes scale with the image height
    (car about 48x28 px, truck/bus 80x44, person 12x30 at 128x256).
    """

    seed: int = 0
    num_sequences: dict[str, int] = field(default_factory=lambda: {"train": 48, "val": 16})
    image_size: tuple[int, int] = (128, 256)  # (H, W)
    ego_speed: tuple[float, float] = (0.0, 8.0)  # camera speed along the street, px/frame
    object_speed: tuple[float, float] = (8.0, 40.0)  # vehicles, relative to the ground, px/frame
    cyclist_speed: tuple[float, float] = (3.0, 16.0)
    pedestrian_speed: tuple[float, float] = (0.5, 2.5)
    num_objects: tuple[int, int] = (5, 10)  # per snippet, inclusive
    class_weights: dict[str, float] = field(
        default_factory=lambda: {"car": 0.44, "truck": 0.08, "bus": 0.08, "person": 0.22, "rider": 0.18}
    )
    label_all_frames: bool = False  # also write labels of all 30 frames under gtFine_sequence/
    cities: dict[str, list[str]] = field(
        default_factory=lambda: {"train": ["synthtown", "simburg"], "val": ["mockholm", "pixelton"]}
    )
    continuous_cities: list[str] = field(default_factory=lambda: ["simburg", "pixelton"])  # one long run each
    png_compression: int = 1

    @classmethod
    def from_dict(cls, values: Mapping | None) -> SyntheticCityConfig:
        """Build from a (possibly partial) dict, e.g. a Hydra node; unknown keys raise naming the valid ones."""
        if values is None:
            return cls()
        if isinstance(values, SyntheticCityConfig):
            return values
        values = _plain(values)
        valid = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - valid)
        if unknown:
            raise ValueError(f"unknown synthetic config key(s) {unknown}; valid keys are {sorted(valid)}")
        kwargs = dict(values)
        if "num_sequences" in kwargs:
            n = kwargs["num_sequences"]
            if isinstance(n, int):
                raise ValueError(f"num_sequences must be a dict {{split: count}} or [train, val], got {n!r}")
            kwargs["num_sequences"] = (
                dict(n) if isinstance(n, Mapping) else {"train": int(n[0]), "val": int(n[1])}
            )
        cfg = cls(**kwargs)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        def _range(name: str, lo: float = 0.0) -> None:
            r = getattr(self, name)
            if len(r) != 2 or not (lo <= r[0] <= r[1]):
                raise ValueError(
                    f"synthetic config {name}={r!r} must be [low, high] with {lo} <= low <= high"
                )

        for name in ("ego_speed", "object_speed", "cyclist_speed", "pedestrian_speed", "num_objects"):
            _range(name)
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            raise ValueError(f"synthetic config image_size={self.image_size!r} must be [H, W], each >= 32")
        for split, count in self.num_sequences.items():
            if count < 0:
                raise ValueError(f"synthetic config num_sequences.{split}={count} must be >= 0")
            if count and not self.cities.get(split):
                raise ValueError(f"synthetic config has {count} {split} sequences but no cities.{split}")
        unknown = sorted(set(self.class_weights) - set(OBJECT_CLASSES))
        if unknown or sum(self.class_weights.values()) <= 0:
            raise ValueError(
                f"synthetic config class_weights={self.class_weights} must weigh {list(OBJECT_CLASSES)} "
                f"with a positive total"
            )

    def to_dict(self) -> dict:
        """JSON-ready form, also the identity of the world (stored in the marker)."""
        return json.loads(json.dumps(asdict(self)))


def world_id(cfg: SyntheticCityConfig | Mapping | None) -> str:
    """Eight hex digits that name a world: the generator's format version and every config value."""
    payload = json.dumps({"format": FORMAT_VERSION, "config": SyntheticCityConfig.from_dict(cfg).to_dict()},
                         sort_keys=True)
    return hashlib.sha1(payload.encode()).hexdigest()[:8]


def world_dir_name(cfg: SyntheticCityConfig | Mapping | None, base: str = "synthetic_city") -> str:
    """The default folder of a world, ``synthetic_city-<world_id>``: two configs never share (and clash in) one
    folder, so another seed or faster objects just generate next to the default world."""
    return f"{base}-{world_id(cfg)}"


def default_config() -> SyntheticCityConfig:
    """The embedded default world (dataclass defaults; needs no yaml)."""
    return SyntheticCityConfig()


def _plain(values) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(values, DictConfig):
            return OmegaConf.to_container(values, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return dict(values)


# ---------------------------------------------------------------------------------------------------------
# Plan: camera and object trajectories (cheap; shared by the renderer and the motion statistics)
# ---------------------------------------------------------------------------------------------------------
@dataclass
class ObjectPlan:
    kind: str  # one of OBJECT_CLASSES
    width: int
    height: int
    bottom: int  # image row of its lowest pixel; larger = nearer the camera, drawn later
    x0: float  # world x of its left edge at frame 0
    velocity: float  # px/frame relative to the ground (sign = direction)

    def left(self, t: int, camera: np.ndarray) -> float:
        """Left edge in image coordinates at frame t."""
        return self.x0 + self.velocity * t - camera[t]


@dataclass
class SnippetPlan:
    camera: np.ndarray  # [30] world x of the image's left edge
    ego_speed: np.ndarray  # [30] px/frame
    objects: list[ObjectPlan]


def _sequence_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(index)])


def _plan_snippet(cfg: SyntheticCityConfig, rng: np.random.Generator) -> SnippetPlan:
    """Ego speed as a smooth sinusoid, and objects placed so that each is in view at some frame."""
    H, W = cfg.image_size
    s = H / 128.0
    t = np.arange(SNIPPET_LENGTH, dtype=np.float64)
    lo, hi = cfg.ego_speed
    base = rng.uniform(lo, hi)
    amp = rng.uniform(0.0, 0.3) * (hi - lo)
    period = rng.uniform(20.0, 60.0)
    phase = rng.uniform(0.0, 2 * math.pi)
    ego = np.clip(base + amp * np.sin(2 * math.pi * t / period + phase), lo, hi)
    camera = np.concatenate([[0.0], np.cumsum(ego[:-1])])

    kinds = list(cfg.class_weights)
    weights = np.array([cfg.class_weights[k] for k in kinds], dtype=np.float64)
    count = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
    vehicle_lane_dir = 1 if rng.random() < 0.5 else -1  # near lane drives this way, far lane the other
    objects = []
    for _ in range(count):
        kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
        if kind in ("car", "truck", "bus"):
            near = rng.random() < 0.5
            bottom = (0.955 if near else 0.80) + rng.uniform(-0.012, 0.012)
            speed = rng.uniform(*cfg.object_speed) * (vehicle_lane_dir if near else -vehicle_lane_dir)
        elif kind == "rider":
            bottom = rng.uniform(0.70, 0.735)
            speed = rng.uniform(*cfg.cyclist_speed) * rng.choice([-1, 1])
        else:
            bottom = rng.uniform(0.60, 0.655)
            speed = rng.uniform(*cfg.pedestrian_speed) * rng.choice([-1, 1])
        depth_scale = 0.75 + 0.3 * bottom
        nominal = {"car": (48, 28), "truck": (80, 44), "bus": (84, 44), "person": (12, 30), "rider": (26, 34)}
        jitter = rng.uniform(0.9, 1.1)
        w = max(4, round(nominal[kind][0] * s * depth_scale * jitter))
        h = max(6, round(nominal[kind][1] * s * depth_scale * jitter))
        # half of the objects are in view during the protocol frames (indices 1..19), the rest at any time
        t_seen = int(
            rng.integers(1, ANNOTATED_INDEX + 1) if rng.random() < 0.5 else rng.integers(0, SNIPPET_LENGTH)
        )
        left_seen = rng.uniform(-0.5 * w, W - 0.5 * w)
        x0 = left_seen + camera[t_seen] - speed * t_seen
        objects.append(ObjectPlan(kind, w, h, min(H - 1, round(bottom * H)), float(x0), float(speed)))
    return SnippetPlan(camera, ego, objects)


def plan_of(cfg: SyntheticCityConfig, split: str, index: int) -> SnippetPlan:
    """The camera and object trajectories of one snippet (what render_snippet draws)."""
    return _plan_snippet(cfg, np.random.default_rng(_sequence_seed(cfg.seed, split, index).spawn(2)[0]))


def motion_statistics(cfg: SyntheticCityConfig | Mapping | None = None, patch_size: int = 16,
                      context_stride: int = 3, min_patches: int = 4) -> dict:  # fmt: skip
    """How far objects move between consecutive context frames, from the trajectories alone (no rendering).

    A step is a frame pair (t, t + context_stride) in which at least a quarter of the object is in view in both.
    `step_share`: steps with apparent displacement > min_patches * patch_size px; `object_share`: objects whose
    median such displacement exceeds it (objects with no step are not counted).
    """
    cfg = SyntheticCityConfig.from_dict(cfg) if not isinstance(cfg, SyntheticCityConfig) else cfg
    W = cfg.image_size[1]
    threshold = min_patches * patch_size
    steps = fast_steps = objects = fast_objects = 0
    per_class: dict[str, list[int]] = {k: [0, 0] for k in OBJECT_CLASSES}
    for split, index in _all_sequences(cfg):
        plan = plan_of(cfg, split, index)
        for obj in plan.objects:
            lefts = np.array([obj.left(t, plan.camera) for t in range(SNIPPET_LENGTH)])
            seen = np.minimum(lefts + obj.width, W) - np.maximum(lefts, 0) >= 0.25 * obj.width
            both = seen[:-context_stride] & seen[context_stride:]
            if not both.any():
                continue
            moved = np.abs(lefts[context_stride:] - lefts[:-context_stride])[both]
            steps += len(moved)
            fast_steps += int((moved > threshold).sum())
            objects += 1
            fast = bool(np.median(moved) > threshold)
            fast_objects += fast
            per_class[obj.kind][0] += 1
            per_class[obj.kind][1] += fast
    return {
        "threshold_px": threshold,
        "context_stride": context_stride,
        "objects": objects,
        "steps": steps,
        "object_share": fast_objects / max(objects, 1),
        "step_share": fast_steps / max(steps, 1),
        "per_class_objects_fast": {k: v for k, v in per_class.items() if v[0]},
    }


def format_statistics(stats: dict) -> str:
    return (
        f"moving objects displaced > {stats['threshold_px']} px (4 patches of 16 px) per context step "
        f"(stride {stats['context_stride']}): {100 * stats['object_share']:.1f}% of {stats['objects']} objects, "
        f"{100 * stats['step_share']:.1f}% of {stats['steps']} object steps; per class [objects, fast]: "
        f"{stats['per_class_objects_fast']}"
    )


# ---------------------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------------------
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


# Texture strength per labelId: (low-frequency multiplicative, per-pixel additive std).
_TEXTURE = {L["road"]: (0.25, 9.0), L["sidewalk"]: (0.15, 6.0), L["building"]: (0.2, 5.0),
            L["vegetation"]: (0.6, 14.0), L["terrain"]: (0.4, 10.0), L["pole"]: (0.1, 3.0),
            L["traffic sign"]: (0.05, 3.0), L["traffic light"]: (0.05, 3.0), L["sky"]: (0.0, 2.0)}  # fmt: skip


def _texture(rgb: np.ndarray, lab: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-class procedural texture on flat-coloured regions: low-frequency shading and grain."""
    h, w = lab.shape
    low = _noise(rng, h, w, 6.0) - 0.5
    grain = rng.standard_normal((h, w), dtype=np.float32)
    mul = np.zeros(256, np.float32)
    add = np.full(256, 4.0, np.float32)
    for label_id, (m, a) in _TEXTURE.items():
        mul[label_id], add[label_id] = m, a
    return rgb * (1.0 + mul[lab] * low)[..., None] + (add[lab] * grain)[..., None]


def _render_background(rng: np.random.Generator, H: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A street panorama `width` px wide: buildings and trees over a tiled sidewalk and a marked road."""
    # -> rgb [H, width, 3] float32, labelIds [H, width] uint8
    s = H / 128.0
    rgb = np.zeros((H, width, 3), np.float32)
    lab = np.full((H, width), L["sky"], np.uint8)
    y_sidewalk, y_road = round(0.56 * H), round(0.66 * H)

    # road: asphalt, a dashed lane marking, kerb
    lab[y_road:] = L["road"]
    rgb[y_road:] = _colour(rng, "grey", "dark") * 0.8 + 15
    y_mark = round(0.87 * H)
    dash, gap, offset = (
        round(rng.uniform(12, 22) * s),
        round(rng.uniform(10, 20) * s),
        int(rng.integers(0, 30)),
    )
    for x in range(-offset, width, dash + gap):
        cv2.rectangle(rgb, (x, y_mark), (x + dash, y_mark + max(1, round(1.5 * s))), (225, 225, 215), -1)
    # sidewalk: tiles
    lab[y_sidewalk:y_road] = L["sidewalk"]
    side = _colour(rng, "grey", "beige", "red")
    rgb[y_sidewalk:y_road] = side
    tile = max(4, round(rng.uniform(8, 14) * s))
    for x in range(int(rng.integers(0, tile)), width, tile):
        cv2.line(rgb, (x, y_sidewalk), (x - tile // 3, y_road - 1), _c(side * 0.75), 1)
    cv2.line(rgb, (0, (y_sidewalk + y_road) // 2), (width, (y_sidewalk + y_road) // 2), _c(side * 0.8), 1)
    cv2.rectangle(rgb, (0, y_road - max(1, round(2 * s))), (width, y_road - 1), _c(side * 1.15 + 10), -1)

    # buildings with windows, gaps with lawns and trees
    x = -int(rng.integers(0, 40))
    trees = []
    while x < width:
        bw = round(rng.uniform(40, 110) * s)
        if rng.random() < 0.22:  # a gap: lawn and trees
            cv2.rectangle(lab, (x, y_sidewalk - round(8 * s)), (x + bw, y_sidewalk - 1), L["terrain"], -1)
            cv2.rectangle(rgb, (x, y_sidewalk - round(8 * s)), (x + bw, y_sidewalk - 1),
                          _c(_colour(rng, "green") * 1.2), -1)  # fmt: skip
            trees += [x + rng.uniform(0.2, 0.8) * bw for _ in range(int(rng.integers(1, 3)))]
        else:
            top = round(rng.uniform(0.05, 0.40) * H)
            wall = _colour(rng, "grey", "beige", "red", "white", "blue")
            cv2.rectangle(lab, (x, top), (x + bw - 1, y_sidewalk - 1), L["building"], -1)
            cv2.rectangle(rgb, (x, top), (x + bw - 1, y_sidewalk - 1), _c(wall), -1)
            ww, wh = max(2, round(rng.uniform(4, 8) * s)), max(2, round(rng.uniform(6, 10) * s))
            sx, sy = ww + max(2, round(rng.uniform(3, 8) * s)), wh + max(2, round(rng.uniform(4, 8) * s))
            glass = _colour(rng, "dark", "blue")
            for wy in range(top + round(4 * s), y_sidewalk - wh - round(6 * s), sy):
                for wx in range(x + round(4 * s), x + bw - ww - round(3 * s), sx):
                    lit = rng.random() < 0.15
                    colour = _c(_colour(rng, "yellow") if lit else glass * rng.uniform(0.8, 1.2))
                    cv2.rectangle(rgb, (wx, wy), (wx + ww - 1, wy + wh - 1), colour, -1)
            door = round(rng.uniform(0.2, 0.7) * bw) + x
            cv2.rectangle(rgb, (door, y_sidewalk - round(12 * s)), (door + round(6 * s), y_sidewalk - 1),
                          _c(wall * 0.5), -1)  # fmt: skip
            if rng.random() < 0.3:
                trees.append(x + rng.uniform(0, bw))  # a street tree in front of the facade
        x += bw

    for tx in trees:  # vegetation: trunk and a crown of blobs (both "vegetation", as in Cityscapes)
        tx = round(tx)
        crown_y, r = round(rng.uniform(0.22, 0.38) * H), round(rng.uniform(9, 17) * s)
        green = _colour(rng, "green")
        cv2.rectangle(lab, (tx - round(1.5 * s), crown_y), (tx + round(1.5 * s), y_sidewalk + round(3 * s)),
                      L["vegetation"], -1)  # fmt: skip
        cv2.rectangle(rgb, (tx - round(1.5 * s), crown_y), (tx + round(1.5 * s), y_sidewalk + round(3 * s)),
                      (90, 65, 40), -1)  # fmt: skip
        for _ in range(int(rng.integers(3, 6))):
            cx, cy = tx + round(rng.uniform(-0.7, 0.7) * r), crown_y + round(rng.uniform(-0.6, 0.4) * r)
            rr = round(rng.uniform(0.5, 0.9) * r)
            cv2.circle(lab, (cx, cy), rr, L["vegetation"], -1)
            cv2.circle(rgb, (cx, cy), rr, _c(green * rng.uniform(0.8, 1.2)), -1)

    x = int(rng.integers(10, 80))
    while x < width:  # poles, some with a traffic sign or a traffic light
        base, top = y_sidewalk + round(rng.uniform(2, 6) * s), round(rng.uniform(0.12, 0.30) * H)
        pw = max(1, round(rng.uniform(1.5, 3) * s))
        grey = _c(_colour(rng, "grey"))
        cv2.rectangle(lab, (x, top), (x + pw - 1, base), L["pole"], -1)
        cv2.rectangle(rgb, (x, top), (x + pw - 1, base), grey, -1)
        u = rng.random()
        if u < 0.45:
            size = max(3, round(rng.uniform(6, 10) * s))
            colour = _c(_colour(rng, "red", "blue", "yellow", "white"))
            if rng.random() < 0.5:
                cv2.circle(lab, (x + pw // 2, top + size // 2), size // 2, L["traffic sign"], -1)
                cv2.circle(rgb, (x + pw // 2, top + size // 2), size // 2, colour, -1)
            else:
                cv2.rectangle(lab, (x - size // 2, top), (x + size // 2, top + size), L["traffic sign"], -1)
                cv2.rectangle(rgb, (x - size // 2, top), (x + size // 2, top + size), colour, -1)
        elif u < 0.65:
            bw, bh = max(2, round(5 * s)), max(4, round(13 * s))
            cv2.rectangle(lab, (x - bw // 2, top), (x + bw // 2, top + bh), L["traffic light"], -1)
            cv2.rectangle(rgb, (x - bw // 2, top), (x + bw // 2, top + bh), (30, 30, 30), -1)
            on = int(rng.integers(3))
            for k, colour in enumerate(((230, 40, 30), (240, 190, 30), (40, 210, 70))):
                cv2.circle(rgb, (x, top + round((k + 0.6) * bh / 3.2)), max(1, bw // 3),
                           colour if k == on else (60, 60, 50), -1)  # fmt: skip
        x += round(rng.uniform(50, 140) * s)
    return _texture(rgb, lab, rng), lab


def _render_sky(rng: np.random.Generator, H: int, W: int) -> np.ndarray:
    """Sky at infinity (it does not scroll): a vertical gradient with clouds."""
    top, horizon = _colour(rng, "blue") * 0.9, np.array([200, 215, 235], np.float32) * rng.uniform(0.85, 1.05)
    a = np.linspace(0, 1, H, dtype=np.float32)[:, None, None]
    sky = np.broadcast_to(top * (1 - a) + horizon * a, (H, W, 3)).copy()
    clouds = np.clip((_noise(rng, H, W, 24.0) - 0.55) * 3.0, 0, 1)[..., None]
    return sky * (1 - clouds) + 240.0 * clouds


def _blank(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.uint8)


def _draw(rgb, lab, shape: str, label_id: int, colour, *geometry, thickness: int | None = None) -> None:
    """Draw one cv2 primitive into both the image and the label map."""
    extra = () if thickness is None else (int(thickness),)
    getattr(cv2, shape)(rgb, *geometry, _c(colour), *extra)
    getattr(cv2, shape)(lab, *geometry, int(label_id), *extra)


def _wheels(rgb, lab, label_id: int, xs, h: int, r: int) -> None:
    for cx in xs:
        _draw(rgb, lab, "circle", label_id, (25, 25, 25), (cx, h - 1 - r), r, thickness=-1)
        cv2.circle(rgb, (cx, h - 1 - r), max(1, r // 2), (140, 140, 140), -1)


def _sprite_vehicle(kind: str, w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """A side view facing right; returns [h, w, 4] float32 (RGB and labelId, 0 = transparent)."""
    rgb, lab = _blank(w, h)
    label_id = L[kind]
    r = max(2, round(0.17 * h))
    glass = _colour(rng, "dark", "blue")
    if kind == "car":
        body = _colour(rng, "grey", "white", "red", "blue", "dark", "yellow", "green")
        y_body = round(0.42 * h)
        _draw(rgb, lab, "rectangle", label_id, body, (0, y_body), (w - 1, h - 1 - r // 2), thickness=-1)
        cabin = np.array([[0.18 * w, y_body], [0.32 * w, 0.04 * h], [0.70 * w, 0.04 * h], [0.86 * w, y_body]])
        _draw(rgb, lab, "fillPoly", label_id, body, [cabin.round().astype(np.int32)])
        inner = np.array(
            [[0.25 * w, y_body - 1], [0.35 * w, 0.14 * h], [0.67 * w, 0.14 * h], [0.78 * w, y_body - 1]]
        )
        cv2.fillPoly(rgb, [inner.round().astype(np.int32)], _c(glass))
        cv2.line(rgb, (round(0.52 * w), round(0.14 * h)), (round(0.52 * w), h - r), _c(body * 0.6), 1)
        cv2.rectangle(rgb, (w - 3, y_body + 2), (w - 1, y_body + 4), (240, 230, 170), -1)
        _wheels(rgb, lab, label_id, (round(0.2 * w), round(0.8 * w)), h, r)
    elif kind == "truck":
        cargo, cab = (
            _colour(rng, "white", "grey", "red", "blue"),
            _colour(rng, "white", "red", "blue", "dark"),
        )
        split_x = round(0.70 * w)
        _draw(rgb, lab, "rectangle", label_id, cargo, (0, 0), (split_x, h - 1 - r), thickness=-1)
        cv2.rectangle(
            rgb, (2, round(0.35 * h)), (split_x - 2, round(0.5 * h)), _c(_colour(rng, "yellow", "red")), -1
        )
        _draw(
            rgb,
            lab,
            "rectangle",
            label_id,
            cab,
            (split_x + 1, round(0.25 * h)),
            (w - 1, h - 1 - r),
            thickness=-1,
        )
        cv2.rectangle(rgb, (split_x + 3, round(0.32 * h)), (w - 3, round(0.55 * h)), _c(glass), -1)
        _wheels(rgb, lab, label_id, (round(0.12 * w), round(0.3 * w), round(0.86 * w)), h, r)
    else:  # bus
        body = _colour(rng, "yellow", "red", "blue", "white")
        _draw(rgb, lab, "rectangle", label_id, body, (0, round(0.04 * h)), (w - 1, h - 1 - r), thickness=-1)
        n = int(rng.integers(5, 8))
        for k in range(n):
            x0 = round((k + 0.15) * w / n)
            cv2.rectangle(
                rgb, (x0, round(0.15 * h)), (x0 + round(0.6 * w / n), round(0.5 * h)), _c(glass), -1
            )
        cv2.rectangle(rgb, (0, round(0.58 * h)), (w - 1, round(0.64 * h)), _c(body * 0.6), -1)
        _wheels(rgb, lab, label_id, (round(0.17 * w), round(0.8 * w)), h, r)
    rgb = rgb * (1 + 0.2 * (_noise(rng, h, w, 5.0) - 0.5))[..., None] + rng.normal(0, 3, (h, w, 1))
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprite_person(w: int, h: int, rng: np.random.Generator, label_id: int, pose: int, legs: bool = True):
    """A pedestrian (or the upper part of a rider) as [h, w, 4]; `pose` animates the legs."""
    rgb, lab = _blank(w, h)
    skin = rng.uniform((120, 80, 60), (235, 195, 165)).astype(np.float32)
    shirt, trousers = _colour(rng, *_COLOUR_POOL), _colour(rng, "dark", "blue", "grey", "beige")
    head = max(1, round(0.1 * h))
    cx = w // 2
    _draw(rgb, lab, "circle", label_id, skin, (cx, head), head, thickness=-1)
    hip = round(0.58 * h) if legs else h - 1
    _draw(rgb, lab, "rectangle", label_id, shirt, (cx - max(1, round(0.3 * w)), 2 * head),
          (cx + max(1, round(0.3 * w)), hip), thickness=-1)  # fmt: skip
    if legs:
        spread = (0, 0.2, 0.35)[pose] * w
        thick = max(1, round(0.22 * w))
        for sign in (-1, 1):
            _draw(
                rgb,
                lab,
                "line",
                label_id,
                trousers,
                (cx, hip),
                (round(cx + sign * spread), h - 1),
                thickness=thick,
            )
    rgb = rgb + rng.normal(0, 3, (h, w, 1))
    return np.dstack([rgb, lab.astype(np.float32)])


def _sprite_cyclist(w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """A bicycle (label bicycle) ridden by a person (label rider), facing right."""
    rgb, lab = _blank(w, h)
    bike_h = round(0.5 * h)
    r = max(2, round(0.24 * w))
    frame = _colour(rng, "dark", "red", "blue", "grey")
    back, front = (r, h - 1 - r), (w - 1 - r, h - 1 - r)
    for centre in (back, front):
        _draw(rgb, lab, "circle", L["bicycle"], (30, 30, 30), centre, r, thickness=max(1, round(0.06 * w)))
    seat, bar = (round(0.4 * w), h - bike_h), (round(0.75 * w), h - bike_h - 1)
    for a, b in (
        (back, seat),
        (seat, front),
        (seat, (w // 2, back[1])),
        ((w // 2, back[1]), front),
        (bar, front),
    ):
        _draw(rgb, lab, "line", L["bicycle"], frame, a, b, thickness=max(1, round(0.06 * w)))
    body = _sprite_person(max(4, round(0.45 * w)), h - bike_h + 2, rng, L["rider"], 0, legs=False)
    bh, bw = body.shape[:2]
    x0 = min(max(0, seat[0] - bw // 2), w - bw)
    mask = body[..., 3] > 0
    rgb[:bh, x0 : x0 + bw][mask] = body[..., :3][mask]
    lab[:bh, x0 : x0 + bw][mask] = L["rider"]
    leg_colour = _colour(rng, "dark", "blue", "grey")
    _draw(
        rgb, lab, "line", L["rider"], leg_colour, seat, (w // 2, back[1]), thickness=max(1, round(0.08 * w))
    )
    _draw(rgb, lab, "line", L["rider"], body[bh // 2, bw // 2, :3], (seat[0], bh // 2), bar, thickness=1)
    return np.dstack([rgb, lab.astype(np.float32)])


def _paste(rgb: np.ndarray, lab: np.ndarray, sprite: np.ndarray, left: int, top: int, flip: bool) -> None:
    """Draw a sprite over a frame (nearer things are pasted later), clipped to the frame."""
    if flip:
        sprite = sprite[:, ::-1]
    h, w = sprite.shape[:2]
    H, W = lab.shape
    x0, x1, y0, y1 = max(left, 0), min(left + w, W), max(top, 0), min(top + h, H)
    if x0 >= x1 or y0 >= y1:
        return
    part = sprite[y0 - top : y1 - top, x0 - left : x1 - left]
    mask = part[..., 3] > 0
    rgb[y0:y1, x0:x1][mask] = part[..., :3][mask]
    lab[y0:y1, x0:x1][mask] = part[..., 3][mask].astype(np.uint8)


def render_snippet(
    cfg: SyntheticCityConfig, split: str, index: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The 30 frames of one snippet as (RGB uint8 [H, W, 3], labelIds uint8 [H, W])."""
    H, W = cfg.image_size
    plan = plan_of(cfg, split, index)
    rng = np.random.default_rng(_sequence_seed(cfg.seed, split, index).spawn(2)[1])  # textures
    pano_rgb, pano_lab = _render_background(rng, H, W + int(math.ceil(plan.camera[-1])) + 2)
    sky = _render_sky(rng, H, W)
    sprites = []
    for obj in plan.objects:
        if obj.kind == "person":
            look = int(rng.integers(2**32))  # one person, four leg poses
            sprites.append([_sprite_person(obj.width, obj.height, np.random.default_rng(look), L["person"], p)
                            for p in (0, 1, 2, 1)])  # fmt: skip
        elif obj.kind == "rider":
            sprites.append([_sprite_cyclist(obj.width, obj.height, rng)])
        else:
            sprites.append([_sprite_vehicle(obj.kind, obj.width, obj.height, rng)])
    light = rng.uniform(0.85, 1.1)
    order = sorted(range(len(plan.objects)), key=lambda i: (plan.objects[i].bottom, i))  # far to near
    for t in range(SNIPPET_LENGTH):
        cam = int(round(plan.camera[t]))
        rgb, lab = pano_rgb[:, cam : cam + W].copy(), pano_lab[:, cam : cam + W].copy()
        is_sky = lab == L["sky"]
        rgb[is_sky] = sky[is_sky]
        for i in order:
            obj = plan.objects[i]
            world_x = obj.x0 + obj.velocity * t
            poses = sprites[i]
            pose = poses[int(abs(world_x) / max(1.0, 0.5 * obj.width)) % len(poses)]
            _paste(rgb, lab, pose, int(round(obj.left(t, plan.camera))), obj.bottom + 1 - obj.height,
                   flip=obj.velocity < 0)  # fmt: skip
        yield np.clip(rgb * light, 0, 255).astype(np.uint8), lab


# ---------------------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------------------
def _all_sequences(cfg: SyntheticCityConfig) -> Iterator[tuple[str, int]]:
    for split in sorted(cfg.num_sequences):
        for index in range(cfg.num_sequences[split]):
            yield split, index


def snippet_location(cfg: SyntheticCityConfig, split: str, index: int) -> tuple[str, str, int]:
    """(city, sequence, first frame number): cities take snippets in turn; a continuous city is one long run
    under sequence 000000 whose frame numbers keep counting, as real frankfurt is."""
    cities = cfg.cities[split]
    city, k = cities[index % len(cities)], index // len(cities)
    if city in cfg.continuous_cities:
        return city, "000000", 7 + 41 * k
    return city, f"{k:06d}", 0


def _write_png(path: Path, image: np.ndarray, level: int) -> None:
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise OSError(f"cannot encode {path}")
    path.write_bytes(data.tobytes())


def _write_snippet(cfg: SyntheticCityConfig, split: str, index: int, root: Path) -> None:
    city, seq, start = snippet_location(cfg, split, index)
    frames_dir = root / "leftImg8bit_sequence" / split / city
    labels_dir, all_labels_dir = root / "gtFine" / split / city, root / "gtFine_sequence" / split / city
    for d in (frames_dir, labels_dir) + ((all_labels_dir,) if cfg.label_all_frames else ()):
        d.mkdir(parents=True, exist_ok=True)
    for t, (rgb, lab) in enumerate(render_snippet(cfg, split, index)):
        frame = start + t
        _write_png(frames_dir / frame_name(city, seq, frame), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                   cfg.png_compression)  # fmt: skip
        if t == ANNOTATED_INDEX:
            _write_png(labels_dir / label_name(city, seq, frame), lab, cfg.png_compression)
        if cfg.label_all_frames:
            _write_png(all_labels_dir / label_name(city, seq, frame), lab, cfg.png_compression)


def _read_marker(root: Path) -> dict | None:
    path = root / MARKER
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(
            f"completion marker {path} is unreadable ({err}); delete {root} to regenerate"
        ) from err


def _differences(old: dict, new: dict) -> list[str]:
    return [f"{k}: {old.get(k)!r} (on disk) != {new.get(k)!r} (requested)"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]  # fmt: skip


def _check_existing(root: Path, cfg: SyntheticCityConfig) -> bool:
    """True when `root` already holds this world; raises when it holds anything else."""
    marker = _read_marker(root)
    if marker is not None:
        diff = _differences(marker.get("config", {}), cfg.to_dict())
        if marker.get("format") != FORMAT_VERSION:
            diff.insert(0, f"format: {marker.get('format')!r} (on disk) != {FORMAT_VERSION} (this df3)")
        if not diff:
            return True
        raise DatasetError(
            f"{root} already holds a synthetic world made with a different config ({'; '.join(diff)}). "
            f"Choose another root for this config, or delete {root} to regenerate it."
        )
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DatasetError(
            f"{root} exists but has no completion marker {MARKER}: it is not a finished synthetic world (an "
            f"interrupted run of an older df3, or another dataset). Delete it or choose another root."
        )
    return False


def _clean_leftovers(root: Path) -> None:
    """Remove temporary folders of killed runs (their process is gone); a live run's folder is left alone."""
    for tmp in root.parent.glob(f"{root.name}.tmp-*"):
        try:
            pid = int(tmp.name.rsplit("-", 1)[1])
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except (ValueError, ProcessLookupError):
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            log.info("removing leftover temporary folder %s", tmp)
            shutil.rmtree(tmp, ignore_errors=True)


def generate(cfg: SyntheticCityConfig | Mapping | None, root: str | Path, verbose: bool = False) -> Path:
    """Write the world of `cfg` at `root` (idempotent: a finished identical world is kept as is)."""
    cfg = SyntheticCityConfig.from_dict(cfg)
    root = Path(root).expanduser().absolute()
    if _check_existing(root, cfg):
        if verbose:
            print(f"{root} already holds this synthetic world ({MARKER} matches); nothing to do")
            print(format_statistics(json.loads((root / MARKER).read_text())["motion"]))
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    _clean_leftovers(root)
    tmp = root.parent / f"{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        counts = {}
        for split, index in _all_sequences(cfg):
            _write_snippet(cfg, split, index, tmp)
            counts[split] = counts.get(split, 0) + 1
        stats = motion_statistics(cfg)
        marker = {"format": FORMAT_VERSION, "config": cfg.to_dict(), "sequences": counts, "motion": stats}
        # The marker is written inside the temporary tree, so the rename below is the single commit point.
        (tmp / MARKER).write_text(json.dumps(marker, indent=2, sort_keys=True) + "\n")
        if root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        try:
            os.replace(tmp, root)
        except OSError:
            if not _check_existing(root, cfg):  # another process finished first with the same world
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        frames = sum(counts.values()) * SNIPPET_LENGTH
        print(f"wrote {sum(counts.values())} snippets ({counts}), {frames} frames of "
              f"{cfg.image_size[0]}x{cfg.image_size[1]} to {root}")  # fmt: skip
        print(format_statistics(stats))
    return root


def ensure_synthetic(
    root: str | Path, cfg: SyntheticCityConfig | Mapping | None = None, verbose: bool = False
) -> Path:
    """Generate the world at `root` unless that exact world is already there (used by prepare_data)."""
    return generate(cfg, root, verbose=verbose)
