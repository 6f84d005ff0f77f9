"""A family of worlds for pretraining: deterministic single frames of many seeds, read by the Cityscapes reader."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

from df3.data.cityscapes import CityscapesSequences, read_image
from df3.data.datamodule import DF3DataModule
from df3.data.errors import DatasetError
from df3.data.synthetic import SyntheticCityConfig, renderer_of
from df3.data.synthetic.family import HELD_OUT, FrameFamilyConfig, drawn_frames, ensure_family, family_id

WORLD = {"image_size": [64, 64]}
FAMILY = {"train_worlds": {"first": 100, "count": 2}, "val_worlds": {"first": 200, "count": 1},
          "snippets": {"train": 2, "val": 1}, "frames": {"train": 2, "val": 1}}  # fmt: skip


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*.png"))}  # fmt: skip


def test_family_is_deterministic_whatever_the_worker_count_and_seeds_draw_different_worlds(tmp_path):
    one = ensure_family(tmp_path / "one", WORLD, FAMILY, workers=1)
    two = ensure_family(tmp_path / "two", WORLD, FAMILY, workers=2)  # spawned processes, the same bytes
    hashes = tree_hashes(one)
    assert hashes == tree_hashes(two)
    assert len(hashes) == 4 * (2 * 2 * 2 + 1 * 1 * 1)  # an image, a label, its disparity and its normals per frame
    images = {k: v for k, v in hashes.items() if k.startswith("leftImg8bit_sequence/train/")}
    by_world = {city: sorted(v for k, v in images.items() if f"/{city}/" in k) for city in ("world0100", "world0101")}
    assert len(set(by_world["world0100"]) | set(by_world["world0101"])) == 8  # two worlds, no frame in common
    # a family frame is the frame a full world of that seed renders: same plan, same textures
    t = drawn_frames(100, 1, 2)[0]
    path = one / "leftImg8bit_sequence" / "train" / "world0100" / f"world0100_000001_{t:06d}_leftImg8bit.png"
    full = renderer_of(SyntheticCityConfig.from_dict({**WORLD, "seed": 100}), "train", 1).frame(t)["rgb"]
    np.testing.assert_array_equal(read_image(path), full)
    assert ensure_family(tmp_path / "one", WORLD, FAMILY) == one  # idempotent: kept as it is
    ds = CityscapesSequences(one, "train", "segmentation", image_size=(64, 64), augment=False)
    assert len(ds) == 8 and {s.city for s in ds.snippets} == {"world0100", "world0101"}
    assert bool(ds[0]["has_label"]) and ds[0]["frames"].shape == (1, 3, 64, 64)


def test_family_refuses_held_out_seeds_and_another_config_at_its_root(tmp_path):
    with pytest.raises(ValueError, match=r"held-out seeds \[5, 6\]"):
        FrameFamilyConfig.from_dict({**FAMILY, "train_worlds": {"first": 5, "count": 2}})
    with pytest.raises(ValueError, match="share seeds"):
        FrameFamilyConfig.from_dict({**FAMILY, "val_worlds": {"first": 101, "count": 1}})
    with pytest.raises(ValueError, match="unknown data.family key"):
        FrameFamilyConfig.from_dict({**FAMILY, "worlds": 3})
    assert min(FrameFamilyConfig().seeds("train")) > max(HELD_OUT)
    root = ensure_family(tmp_path / "f", WORLD, FAMILY, workers=1)
    other = {**FAMILY, "frames": {"train": 1, "val": 1}}
    assert family_id(WORLD, other) != family_id(WORLD, FAMILY)
    with pytest.raises(DatasetError, match="another config"):
        ensure_family(root, WORLD, other)


def test_datamodule_reads_a_family_in_segmentation_mode_only(tmp_path):
    kw = {"synthetic": WORLD, "family": FAMILY, "image_size": (64, 64), "batch_size": 4, "label_frames": "annotated"}
    dm = DF3DataModule(tmp_path / "fam", "synthetic_family", train_mode="segmentation", val_sets=["segmentation"],
                       **kw)  # fmt: skip
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["frames"].shape == (4, 1, 3, 64, 64) and all(c.startswith("world01") for c in batch["city"])
    assert {c for c in next(iter(dm.val_dataloader()[0]))["city"]} == {"world0200"}
    with pytest.raises(ValueError, match="single frames"):
        DF3DataModule(tmp_path / "fam", "synthetic_family", train_mode="forecasting", val_sets=["eval_short"], **kw)
