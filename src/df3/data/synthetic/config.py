"""The synthetic world's configuration: everything that decides its bytes, and the folder name derived from it."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields

from df3.utils.cfg import plain

FORMAT_VERSION = 4  # 4: depth and normals beside every label (the other files' bytes as in 3); 3: street furniture
#   a patch wide, narrower street; 2: forward-driving street; 1: side-scroller
OBJECT_CLASSES = ("car", "truck", "bus", "person", "rider")  # "rider" = a cyclist: rider on a bicycle
_RANGES = ("ego_speed", "vehicle_speed", "cyclist_speed", "pedestrian_speed", "num_objects", "ego_accel",
           "object_distance")


@dataclass
class SyntheticCityConfig:
    """Everything that decides the bytes of a synthetic world; two worlds with equal configs are identical.

    Lengths are in metres, speeds in metres per frame (the world runs at Cityscapes' 17 fps, so 0.5 m/frame is
    8.5 m/s), the camera is a pinhole of focal length ``focal * W`` px at ``camera_height`` m, looking down the
    street with its vanishing point at row ``horizon * H``.
    """

    seed: int = 0
    num_sequences: dict[str, int] = field(default_factory=lambda: {"train": 48, "val": 48})
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the written frames
    focal: float = 1.5  # focal length as a multiple of the image width (1.5: 37 degrees horizontal field of view)
    horizon: float = 0.42  # row of the vanishing point as a share of the height
    camera_height: float = 1.2
    hood: float = 0.1  # share of rows at the bottom covered by the ego vehicle (labelId "ego vehicle", ignored)
    ego_speed: tuple[float, float] = (0.3, 0.9)  # m/frame, the speed a snippet starts at (5 to 15 m/s)
    ego_accel: tuple[float, float] = (0.01, 0.03)  # m/frame^2 of a speed change (3 to 9 m/s^2)
    ego_event_rate: float = 0.6  # probability that the ego brakes, stops or speeds up within a snippet
    vehicle_speed: tuple[float, float] = (0.15, 0.5)  # along the street, both directions
    cyclist_speed: tuple[float, float] = (0.1, 0.3)
    pedestrian_speed: tuple[float, float] = (0.03, 0.08)
    num_objects: tuple[int, int] = (6, 12)  # per snippet, inclusive
    object_distance: tuple[float, float] = (3.0, 15.0)  # ahead of the camera at the frame an object is placed in view
    class_weights: dict[str, float] = field(
        default_factory=lambda: {"car": 0.46, "truck": 0.07, "bus": 0.07, "person": 0.25, "rider": 0.15}
    )
    supersample: int = 2  # render at this multiple of image_size and downsample (anti-aliasing)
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
        values = plain(values)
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
        for name in ("image_size", *_RANGES):
            if name in kwargs:
                kwargs[name] = tuple(kwargs[name])
        cfg = cls(**kwargs)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        for name in _RANGES:
            r = getattr(self, name)
            if len(r) != 2 or not (0 <= r[0] <= r[1]):
                raise ValueError(f"synthetic config {name}={r!r} must be [low, high] with 0 <= low <= high")
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            raise ValueError(f"synthetic config image_size={self.image_size!r} must be [H, W], each >= 32")
        if not (0.2 <= self.horizon <= 0.6) or not (0.0 <= self.hood < 0.3) or self.focal <= 0:
            raise ValueError(f"synthetic config horizon={self.horizon} (0.2..0.6), hood={self.hood} (0..0.3) and "
                             f"focal={self.focal} (> 0) are out of range")
        if self.supersample < 1:
            raise ValueError(f"synthetic config supersample={self.supersample} must be >= 1")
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
