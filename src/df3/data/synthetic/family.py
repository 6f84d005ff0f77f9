"""A family of worlds for pretraining: single labelled frames drawn from many generator seeds, in the Cityscapes
layout, so that the backbone meets thousands of streets rather than one world's 150.

Pretraining reads single frames (no snippets, no time), so a family renders only the frames it uses: for each world
(a generator seed; every other config value is the base world's) ``snippets`` snippets of its split, and ``frames``
frames of each, chosen by a seeded draw. Each frame is written as an annotated frame (its image under
``leftImg8bit_sequence/``, its labelIds under ``gtFine/``, its depth and normals beside them), city ``world<seed>``,
sequence = the snippet's index, frame number = its index in the snippet, so the Cityscapes reader reads it in
segmentation mode.

The training worlds come from the ``train`` split of ``train_worlds``; the validation frames from the ``val`` split
of ``val_worlds``. Seeds in ``HELD_OUT`` (the demo's world, the worlds the docs and the floors score on, the worlds
the tests write) are refused as training worlds: they stay unseen. The tree is written like a world's: in
``<root>.tmp-<pid>`` with its marker ``df3_family.json``, renamed into place; equal configs give identical bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zlib
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from df3.data.cityscapes import frame_name, label_name
from df3.data.errors import DatasetError
from df3.data.synthetic.config import FORMAT_VERSION, SyntheticCityConfig
from df3.data.synthetic.plan import SNIPPET_LENGTH
from df3.data.synthetic.render import renderer_of
from df3.data.synthetic.write import _clean_leftovers, _differences, _write_png, rename_into_place, write_dense
from df3.utils.cfg import plain

FAMILY_MARKER = "df3_family.json"
FAMILY_FORMAT = 1
HELD_OUT = tuple(range(10))  # never a training world: the demo's (0), the ones docs, floors and tests score on
SPLIT_OF = {"train": "train_worlds", "val": "val_worlds"}  # family split -> the worlds it draws from
# world keys that decide nothing a family writes (it sets the seed and the snippets itself, writes no sequences)
NOT_FAMILY_KEYS = ("seed", "num_sequences", "label_all_frames", "cities", "continuous_cities")


@dataclass
class FrameFamilyConfig:
    """Which frames of which worlds a family holds. ``train_worlds`` / ``val_worlds``: ``{first, count}``, the
    generator seeds first .. first + count - 1; ``snippets`` / ``frames``: per world and split, how many snippets
    of that world's split, and how many frames of each."""

    train_worlds: dict[str, int] = field(default_factory=lambda: {"first": 100, "count": 32})
    val_worlds: dict[str, int] = field(default_factory=lambda: {"first": 200, "count": 4})
    snippets: dict[str, int] = field(default_factory=lambda: {"train": 64, "val": 16})
    frames: dict[str, int] = field(default_factory=lambda: {"train": 4, "val": 2})

    @classmethod
    def from_dict(cls, values: Mapping | FrameFamilyConfig | None) -> FrameFamilyConfig:
        if values is None:
            return cls()
        if isinstance(values, FrameFamilyConfig):
            return values
        values = plain(values)
        valid = set(cls.__dataclass_fields__)
        unknown = sorted(set(values) - valid)
        if unknown:
            raise ValueError(f"unknown data.family key(s) {unknown}; valid keys are {sorted(valid)}")
        cfg = cls(**{k: dict(v) for k, v in values.items()})
        cfg.validate()
        return cfg

    def seeds(self, split: str) -> list[int]:
        """The generator seeds of ``split``'s worlds."""
        w = getattr(self, SPLIT_OF[split])
        return list(range(int(w["first"]), int(w["first"]) + int(w["count"])))

    def validate(self) -> None:
        for name in SPLIT_OF.values():
            w = getattr(self, name)
            if set(w) != {"first", "count"} or int(w["first"]) < 0 or int(w["count"]) < 1:
                raise ValueError(f"data.family.{name}={w!r}: expected {{first: seed >= 0, count: >= 1}}")
        for name in ("snippets", "frames"):
            v = getattr(self, name)
            if set(v) != set(SPLIT_OF) or min(int(x) for x in v.values()) < 1:
                raise ValueError(f"data.family.{name}={v!r}: expected {{train: >= 1, val: >= 1}}")
        if max(self.frames.values()) > SNIPPET_LENGTH:
            raise ValueError(f"data.family.frames={self.frames}: a snippet has {SNIPPET_LENGTH} frames")
        seen = sorted(set(self.seeds("train")) & set(HELD_OUT))
        if seen:
            raise ValueError(f"data.family.train_worlds={self.train_worlds} includes held-out seeds {seen} "
                             f"(df3.data.synthetic.family.HELD_OUT = {HELD_OUT[0]}..{HELD_OUT[-1]}): choose seeds "
                             "outside them, they are the worlds pretraining must not see")
        both = sorted(set(self.seeds("train")) & set(self.seeds("val")))
        if both:
            raise ValueError(f"data.family: train_worlds and val_worlds share seeds {both}")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


def base_world(world: SyntheticCityConfig | Mapping | None) -> dict:
    """The base world's config without the keys a family decides itself (NOT_FAMILY_KEYS)."""
    cfg = SyntheticCityConfig.from_dict(world).to_dict()
    return {k: v for k, v in cfg.items() if k not in NOT_FAMILY_KEYS}


def family_marker(world, family) -> dict:
    """What identifies a family (its marker, less the frame counts): both formats, the base world, the family."""
    return {"format": [FORMAT_VERSION, FAMILY_FORMAT], "world": base_world(world),
            "family": FrameFamilyConfig.from_dict(family).to_dict()}


def family_id(world: SyntheticCityConfig | Mapping | None, family: FrameFamilyConfig | Mapping | None) -> str:
    """Eight hex digits naming a family (family_marker's hash)."""
    return hashlib.sha1(json.dumps(family_marker(world, family), sort_keys=True).encode()).hexdigest()[:8]


def family_dir_name(world, family, base: str = "synthetic_family") -> str:
    return f"{base}-{family_id(world, family)}"


def city_of(seed: int) -> str:
    return f"world{int(seed):04d}"


def drawn_frames(seed: int, index: int, count: int) -> list[int]:
    """The frames (indices in the snippet) a family takes from snippet ``index`` of world ``seed``: a seeded draw
    of its own, apart from the world's streams, so the world's bytes are those a full world writes."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(b"family"), int(index)]))
    return sorted(int(t) for t in rng.choice(SNIPPET_LENGTH, size=count, replace=False))


def write_world_frames(world: dict, seed: int, split: str, snippets: int, frames: int, root: str) -> int:
    """Render and write the drawn frames of ``snippets`` snippets of world ``seed``'s ``split``; -> frames written."""
    cv2.setNumThreads(0)  # one thread per process: the processes are the parallelism
    cfg = SyntheticCityConfig.from_dict({**world, "seed": int(seed), "num_sequences": {split: snippets}})
    city = city_of(seed)
    images, labels = (Path(root) / d / split / city for d in ("leftImg8bit_sequence", "gtFine"))
    images.mkdir(parents=True, exist_ok=True)
    labels.mkdir(parents=True, exist_ok=True)
    written = 0
    for index in range(snippets):
        renderer, sequence = renderer_of(cfg, split, index), f"{index:06d}"
        for t in drawn_frames(seed, index, frames):
            f = renderer.frame(t)
            _write_png(images / frame_name(city, sequence, t), cv2.cvtColor(f["rgb"], cv2.COLOR_RGB2BGR),
                       cfg.png_compression)
            _write_png(labels / label_name(city, sequence, t), f["label"], cfg.png_compression)
            write_dense(cfg, Path(root), split, city, sequence, t, f)
            written += 1
    return written


def _check_family(root: Path, marker: dict) -> bool:
    path = root / FAMILY_MARKER
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DatasetError(f"family marker {path} is unreadable ({err}); delete {root} to regenerate") from err
        diff = _differences({k: old.get(k) for k in ("format", "world", "family")},
                            {k: marker[k] for k in ("format", "world", "family")})
        if not diff:
            return True
        raise DatasetError(f"{root} already holds a family of worlds made with another config ({'; '.join(diff)}); "
                           f"choose another root, or delete {root} to regenerate it")
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DatasetError(f"{root} exists but has no marker {FAMILY_MARKER}: it is not a finished family of worlds. "
                           "Delete it or choose another root.")
    return False


def ensure_family(root: str | Path, world: SyntheticCityConfig | Mapping | None,
                  family: FrameFamilyConfig | Mapping | None, workers: int | None = None,
                  verbose: bool = False, write: bool = True) -> Path:
    """Write the family at ``root`` unless that exact family is there (idempotent); ``write=False`` only checks.
    ``workers`` processes render worlds in parallel (default: the CPU count); the bytes do not depend on it."""
    family_cfg = FrameFamilyConfig.from_dict(family)
    marker, base = family_marker(world, family_cfg), base_world(world)
    root = Path(root).expanduser().absolute()
    if _check_family(root, marker):
        return root
    if not write:
        raise DatasetError(f"{root} holds no family of worlds ({FAMILY_MARKER} missing), and writing was not allowed")
    root.parent.mkdir(parents=True, exist_ok=True)
    _clean_leftovers(root)
    tmp = root.parent / f"{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    jobs = [(base, seed, split, family_cfg.snippets[split], family_cfg.frames[split], str(tmp))
            for split in SPLIT_OF for seed in family_cfg.seeds(split)]
    try:
        workers = min(len(jobs), workers or os.cpu_count() or 1)
        if workers == 1:
            counts = [write_world_frames(*job) for job in jobs]
        else:  # spawned: the parent may hold torch's and OpenCV's thread pools, which fork does not copy safely
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
                counts = list(pool.map(write_world_frames, *zip(*jobs)))
        marker["frames"] = {split: sum(n for (_, _, s, *_), n in zip(jobs, counts) if s == split) for split in SPLIT_OF}
        (tmp / FAMILY_MARKER).write_text(json.dumps(marker, indent=2, sort_keys=True) + "\n")
        rename_into_place(tmp, root, lambda: _check_family(root, marker))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        print(f"wrote a family of {len(family_cfg.seeds('train'))} training and {len(family_cfg.seeds('val'))} "
              f"validation worlds ({marker['frames']} frames) to {root}")
    return root
