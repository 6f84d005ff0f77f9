"""The plan of a snippet: the street's layout, the ego camera's path and every object's trajectory, in metres.

A plan is cheap (no pixels): the renderer draws it, the motion statistics and the warp ceilings read it. Four
random streams are drawn from one seed per snippet, so that changing one part never moves another: the ego's
speed profile, the street's layout (a fixed stretch of street, whatever the camera's path), the objects (placed
relative to the logged ego path), and the textures (df3.data.synthetic.render).

World axes: X to the right, Y up, Z along the street (the camera drives towards +Z). The street is a two-lane
road (|X| < ROAD), sidewalks up to the facades at |X| = FACADE, poles and trees on the sidewalks.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from df3.data.synthetic.config import OBJECT_CLASSES, SyntheticCityConfig

SNIPPET_LENGTH = 30
ANNOTATED_INDEX = 19  # the 20th frame of a snippet is annotated, as in Cityscapes

ROAD, FACADE = 4.0, 8.0  # half-width of the road and lateral position of the facades, m
EGO_LANE_X = 2.0  # the camera drives in the right lane
CROSS_WIDTH = 10.0  # cross streets: an open gap in both facades, road across, m along the street
STREET_Z = (-20.0, 260.0)  # the stretch of street every snippet's layout covers, m
NEAR = 2.0  # billboards nearer than this to the camera are not drawn, m
# (width, height) in metres
OBJECT_SIZE = {"car": (1.8, 1.5), "truck": (2.5, 3.4), "bus": (2.6, 3.2), "person": (0.62, 1.75),
               "rider": (0.6, 1.8)}  # fmt: skip
VEHICLE_LENGTH = {"car": 4.2, "truck": 7.0, "bus": 11.0}  # the width of a vehicle seen from the side
STREAMS = ("ego", "layout", "objects", "textures")


@dataclass
class Billboard:
    """An upright flat thing facing the camera: a moving object, or a static pole or tree.

    x, z: [30] world position of its bottom centre at every frame (constant for static things).
    """

    kind: str  # one of OBJECT_CLASSES, or "pole", "tree"
    width: float
    height: float
    x: np.ndarray
    z: np.ndarray
    facing: str = "rear"  # vehicles, cyclists: "rear" (driving away), "front" (oncoming), "side" (crossing)
    attachment: str | None = None  # poles: "sign", "light" or None


@dataclass
class Street:
    """Facade segments and grass verges per side (-1 left, +1 right), cross streets, and the static billboards."""

    segments: dict[int, np.ndarray]  # side -> [S, 4] rows (z_start, z_end, kind, height); kind 0 building,
    #                                  1 vegetation, 2 open (a cross street)
    crossings: np.ndarray  # [K] z where a cross street starts (it spans CROSS_WIDTH)
    verges: dict[int, np.ndarray]  # side -> [V, 2] rows (z_start, z_end) of grass between kerb and sidewalk
    statics: list[Billboard]


@dataclass
class SnippetPlan:
    camera_z: np.ndarray  # [30] world Z of the camera
    ego_speed: np.ndarray  # [30] m/frame: camera_z[t + 1] - camera_z[t]
    street: Street
    objects: list[Billboard]


def all_sequences(cfg: SyntheticCityConfig) -> Iterator[tuple[str, int]]:
    """(split, index) of every snippet of the world, in writing order."""
    for split in sorted(cfg.num_sequences):
        for index in range(cfg.num_sequences[split]):
            yield split, index


def sequence_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(index)])


def streams(cfg: SyntheticCityConfig, split: str, index: int) -> dict[str, np.random.Generator]:
    """The snippet's independent random streams, by name (STREAMS)."""
    seqs = sequence_seed(cfg.seed, split, index).spawn(len(STREAMS))
    return {name: np.random.default_rng(s) for name, s in zip(STREAMS, seqs)}


def ego_profile(cfg: SyntheticCityConfig, rng: np.random.Generator) -> np.ndarray:
    """[30] speed per frame: a cruise, and with probability ego_event_rate one change at a random frame (brake to
    a stop, slow down, speed up, or pull away from a stop), reached at a constant acceleration."""
    lo, hi = cfg.ego_speed
    v0 = rng.uniform(lo, hi)
    accel = rng.uniform(*cfg.ego_accel)
    start, target = v0, v0
    t_event = SNIPPET_LENGTH
    if rng.random() < cfg.ego_event_rate:
        t_event = int(rng.integers(4, SNIPPET_LENGTH - 2))
        kind = rng.choice(["stop", "slow", "faster", "go"], p=[0.3, 0.25, 0.25, 0.2])
        if kind == "stop":
            target = 0.0
        elif kind == "slow":
            target = v0 * rng.uniform(0.2, 0.6)
        elif kind == "faster":
            target = min(hi * 1.2, v0 + rng.uniform(0.15, 0.3))
        else:  # waiting at a stop, then pulling away
            start, target = 0.0, rng.uniform(max(lo, 0.2), hi)
    speed, v = start, np.empty(SNIPPET_LENGTH)
    for t in range(SNIPPET_LENGTH):
        if t >= t_event:
            speed += float(np.clip(target - speed, -accel, accel))
        v[t] = speed
    return v


def _street(cfg: SyntheticCityConfig, rng: np.random.Generator) -> Street:
    z0, z1 = STREET_Z
    crossings, z = [], z0 + rng.uniform(30, 70)
    while z < z1:
        crossings.append(z)
        z += rng.uniform(50, 90)
    segments, verges, statics = {}, {}, []
    for side in (-1, 1):
        rows, z, pending = [], z0 - rng.uniform(0, 10), list(crossings)
        while z < z1:
            if rng.random() < 0.2:  # trees and hedges
                length, kind, height = rng.uniform(6, 16), 1, rng.uniform(2.5, 6.0)
            else:
                length, kind, height = rng.uniform(10, 30), 0, rng.uniform(6.0, 18.0)
            if pending and z + length > pending[0]:  # cut at the cross street, which is open
                rows += [(z, pending[0], kind, height), (pending[0], pending[0] + CROSS_WIDTH, 2, 0.0)]
                z = pending.pop(0) + CROSS_WIDTH
                continue
            rows.append((z, z + length, kind, height))
            z += length
        segments[side] = np.array([r for r in rows if r[1] > r[0]])
        v, z = [], z0 + rng.uniform(0, 20)
        while z < z1:
            length = rng.uniform(8, 25)
            v.append((z, z + length))
            z += length + rng.uniform(6, 25)
        verges[side] = np.array(v)
        z = z0 + rng.uniform(0, 15)
        while z < z1:  # poles with a sign or a traffic light, on the kerb side of the sidewalk
            attachment = rng.choice(["sign", "light", None], p=[0.45, 0.25, 0.3])
            # street furniture is chunky, as in a scale model: a sign panel or a light box spans a patch or more
            # at the distances objects are seen (docs/data.md, "Thin structures")
            width = {"sign": rng.uniform(1.6, 2.0), "light": rng.uniform(1.1, 1.3), None: rng.uniform(0.8, 1.0)}[
                attachment]
            height = rng.uniform(4.5, 6.5)
            statics.append(_static("pole", side * rng.uniform(ROAD + 0.8, ROAD + 1.4), z, width, height, attachment))
            z += rng.uniform(12, 30)
        z = z0 + rng.uniform(0, 20)
        while z < z1:  # street trees
            statics.append(_static("tree", side * rng.uniform(FACADE - 0.4, FACADE + 0.3), z, rng.uniform(2.2, 3.6),
                                   rng.uniform(4.5, 7.5)))  # fmt: skip
            z += rng.uniform(15, 45)
    return Street(segments=segments, crossings=np.array(crossings), verges=verges, statics=statics)


def _static(kind, x, z, width, height, attachment=None) -> Billboard:
    return Billboard(kind, float(width), float(height), np.full(SNIPPET_LENGTH, float(x)),
                     np.full(SNIPPET_LENGTH, float(z)), attachment=attachment)  # fmt: skip


def _objects(cfg: SyntheticCityConfig, rng: np.random.Generator, camera_z: np.ndarray,
             crossings: np.ndarray) -> list[Billboard]:  # fmt: skip
    """Vehicles in the ego lane (about the ego's speed), oncoming, parked, or crossing at a cross street; cyclists
    near the kerbs; pedestrians walking along the sidewalks or across the road. Each is placed in view
    (object_distance ahead) at some frame; crossing traffic at the nearest cross street in that range."""
    kinds = [k for k in OBJECT_CLASSES if k in cfg.class_weights]  # canonical order: equal configs, equal worlds
    weights = np.array([cfg.class_weights[k] for k in kinds], dtype=np.float64)
    count = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
    t = np.arange(SNIPPET_LENGTH, dtype=np.float64)
    mean_ego = float(np.diff(camera_z).mean())
    lo, hi = cfg.object_distance
    objects = []
    for _ in range(count):
        kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
        vx, facing = 0.0, "rear"
        t_seen = int(rng.integers(1, ANNOTATED_INDEX + 1) if rng.random() < 0.7 else rng.integers(0, SNIPPET_LENGTH))
        ahead = crossings - camera_z[t_seen]
        crossing = crossings[(ahead > lo + 2) & (ahead < hi + 5)]
        if kind in ("car", "truck", "bus"):
            lanes, p = ["ego", "oncoming", "parked_right", "parked_left", "crossing"], [0.25, 0.25, 0.15, 0.1, 0.25]
            lane = rng.choice(lanes, p=p) if len(crossing) else rng.choice(lanes[:4], p=np.array(p[:4]) / sum(p[:4]))
            if lane == "crossing":  # across the street, seen from the side, in one of the cross street's lanes
                direction = rng.choice([-1, 1])
                vx = direction * rng.uniform(*cfg.vehicle_speed)
                z_lane = crossing[0] + (0.3 if direction > 0 else 0.7) * CROSS_WIDTH
                x_seen = rng.uniform(-ROAD, ROAD)
                w, h = VEHICLE_LENGTH[kind] * rng.uniform(0.9, 1.1), OBJECT_SIZE[kind][1] * rng.uniform(0.9, 1.1)
                objects.append(Billboard(kind, float(w), float(h), x_seen + vx * (t - t_seen),
                                         np.full(SNIPPET_LENGTH, z_lane), facing="side"))  # fmt: skip
                continue
            x0 = {"ego": EGO_LANE_X, "oncoming": -EGO_LANE_X, "parked_right": ROAD - 0.9,
                  "parked_left": -ROAD + 0.9}[lane]
            x0 += rng.uniform(-0.25, 0.25)
            vz = {"ego": max(0.0, mean_ego + rng.uniform(-0.25, 0.15)), "oncoming": -rng.uniform(*cfg.vehicle_speed),
                  "parked_right": 0.0, "parked_left": 0.0}[lane]  # fmt: skip
            facing = "front" if lane in ("oncoming", "parked_left") else "rear"
            near = 2.0 if lane == "ego" else 1.0  # metres beyond object_distance's low end
        elif kind == "rider":
            side = 1 if rng.random() < 0.6 else -1
            x0, vz = side * rng.uniform(ROAD - 1.6, ROAD - 1.1), side * rng.uniform(*cfg.cyclist_speed)
            facing, near = ("rear" if side > 0 else "front"), 1.0
        else:  # person
            if rng.random() < 0.3:  # crossing the road, at a cross street's crosswalk where there is one
                x0, vz = rng.uniform(-ROAD - 1, ROAD + 1), 0.0
                vx = rng.choice([-1, 1]) * rng.uniform(*cfg.pedestrian_speed)
            else:
                x0 = rng.choice([-1, 1]) * rng.uniform(ROAD + 0.6, FACADE - 0.4)
                vz = rng.choice([-1, 1]) * rng.uniform(*cfg.pedestrian_speed)
            near = 0.0
            if vx and len(crossing):
                w, h = (s * rng.uniform(0.9, 1.1) for s in OBJECT_SIZE[kind])
                objects.append(Billboard(kind, float(w), float(h), x0 + vx * (t - t_seen),
                                         np.full(SNIPPET_LENGTH, crossing[0] - 1.5)))  # fmt: skip
                continue
        w, h = (s * rng.uniform(0.9, 1.1) for s in OBJECT_SIZE[kind])
        ahead = lo + near + (hi - lo - near) * rng.random() ** 1.5  # more objects near than far
        z_seen = camera_z[t_seen] + ahead
        objects.append(Billboard(kind, float(w), float(h), x0 + vx * (t - t_seen), z_seen + vz * (t - t_seen),
                                 facing=facing))  # fmt: skip
    return objects


def plan_of(cfg: SyntheticCityConfig, split: str, index: int, ego_speed: np.ndarray | None = None) -> SnippetPlan:
    """The plan of one snippet. ``ego_speed`` ([30] m/frame) replaces the logged ego profile (a counterfactual
    drive through the same street, among the same objects on the same trajectories)."""
    rngs = streams(cfg, split, index)
    logged = ego_profile(cfg, rngs["ego"])
    logged_z = np.concatenate([[0.0], np.cumsum(logged[:-1])])
    street = _street(cfg, rngs["layout"])
    objects = _objects(cfg, rngs["objects"], logged_z, street.crossings)
    speed = logged if ego_speed is None else np.asarray(ego_speed, dtype=np.float64)
    if speed.shape != (SNIPPET_LENGTH,):
        raise ValueError(f"ego_speed must have {SNIPPET_LENGTH} values (m/frame), got shape {speed.shape}")
    camera_z = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    return SnippetPlan(camera_z, speed, street, objects)


def frame_times(fps: float, world_fps: float) -> np.ndarray:
    """The world frames (units of 1 / ``world_fps`` s) a snippet rendered at ``fps`` shows: k * world_fps / fps
    from 0 up to the snippet's last frame. At ``fps == world_fps``: 0, 1, ..., SNIPPET_LENGTH - 1."""
    if not fps > 0:
        raise ValueError(f"fps={fps}: expected a positive frame rate")
    count = int(np.floor((SNIPPET_LENGTH - 1) * fps / world_fps + 1e-9)) + 1
    return np.arange(count, dtype=np.float64) * (world_fps / fps)


def resample(plan: SnippetPlan, times: np.ndarray) -> SnippetPlan:
    """The plan seen at ``times`` (world frames, fractional; ``frame_times``): positions linearly interpolated
    between the world's frames (each frame's motion is constant within it), ego_speed in metres per new frame."""
    grid = np.arange(SNIPPET_LENGTH, dtype=np.float64)
    step = float(times[1] - times[0]) if len(times) > 1 else 1.0

    def at(values: np.ndarray) -> np.ndarray:
        return np.interp(times, grid, values)

    def moved(b: Billboard) -> Billboard:
        return replace(b, x=at(b.x), z=at(b.z))

    street = replace(plan.street, statics=[moved(b) for b in plan.street.statics])
    return SnippetPlan(at(plan.camera_z), at(plan.ego_speed) * step, street, [moved(b) for b in plan.objects])
