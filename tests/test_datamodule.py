"""DF3DataModule: batches of every mode from the synthetic world, and the Hydra configs that build it."""

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from df3.config import (
    CONF_DIR,  # (importing df3.config registers the ${df3_world:...} resolver the yaml uses)
)
from df3.data.cityscapes import NUM_CLASSES
from df3.data.datamodule import DF3DataModule
from df3.data.synthetic import MARKER, world_dir_name

CONF = CONF_DIR / "data"
TINY = {"num_sequences": {"train": 4, "val": 2}, "image_size": [64, 128], "label_all_frames": True}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dm") / "synthetic_city"
    DF3DataModule(root, synthetic=TINY).prepare_data()
    assert (root / MARKER).is_file()
    return root


def make(world, **kwargs) -> DF3DataModule:
    kwargs = {"synthetic": TINY, "image_size": (32, 64), "batch_size": 2, **kwargs}
    dm = DF3DataModule(world, **kwargs)
    dm.setup("fit")
    return dm


def test_batches_of_every_mode(world):
    dm = make(world, train_mode="forecasting", val_sets=["segmentation", "eval_short", "eval_mid"])
    assert dm.val_set_names == ["segmentation", "eval_short", "eval_mid"]
    batch = next(iter(dm.train_dataloader()))
    assert batch["frames"].shape == (2, 4, 3, 32, 64) and batch["frames"].dtype == torch.float32
    assert batch["target_frames"].shape == (2, 1, 3, 32, 64)
    assert batch["label"].shape == (2, 32, 64) and batch["label"].dtype == torch.int64
    assert batch["context_frame_ids"].shape == (2, 4) and isinstance(batch["city"], list)

    segmentation, short, mid = (next(iter(loader)) for loader in dm.val_dataloader())
    assert segmentation["frames"].shape == (2, 1, 3, 32, 64) and "target_frames" not in segmentation
    assert short["frames"].shape == (2, 4, 3, 32, 64) and short["target_frames"].shape == (2, 1, 3, 32, 64)
    assert mid["target_frames"].shape == (2, 3, 3, 32, 64)
    a = mid["annotated_frame_id"]
    assert torch.equal(mid["target_frame_ids"], torch.stack([a - 6, a - 3, a], 1))
    assert torch.equal(short["context_frame_ids"][:, -1], a - 3)
    for batch in (segmentation, short, mid):
        assert batch["has_label"].all() and ((batch["label"] < NUM_CLASSES) | (batch["label"] == 255)).all()
    assert len(dm.test_dataloader()) == 3

    seg = make(world, train_mode="segmentation", val_sets=["eval_mid"], batch_size=3)
    batch = next(iter(seg.train_dataloader()))
    assert batch["frames"].shape == (3, 1, 3, 32, 64) and batch["label"].shape == (3, 32, 64)
    assert isinstance(seg.val_dataloader(), list) and len(seg.val_dataloader()) == 1  # always a list


def test_subsets_and_bad_names(world):
    dm = make(world, max_train_samples=2, max_val_samples=1, val_sets=["eval_short"])
    assert len(dm.train_set) == 2 and len(dm.val_datasets[0]) == 1
    with pytest.raises(ValueError, match=r"\['eval_long'\]"):
        DF3DataModule(world, val_sets=["eval_long"])
    with pytest.raises(ValueError, match="unknown train_mode 'eval'"):
        DF3DataModule(world, train_mode="eval")


def test_yaml_configs_instantiate(world, tmp_path):
    # composed as df3-train composes them: the group's schema, the stage's train_mode / val_sets
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[f"paths.data_dir={world.parent}", f"paths.cityscapes_root={tmp_path / 'cs'}"])
        real_cfg = compose("train", overrides=["data=cityscapes", f"paths.cityscapes_root={tmp_path / 'cs'}"]).data
    cfg.data.synthetic = OmegaConf.merge(cfg.data.synthetic, TINY)
    # the yaml's root names the world by its config (df3.config registers ${df3_world:...}); use the fixture's
    assert cfg.data.root == str(world.parent / world_dir_name(cfg.data.synthetic))
    cfg.data.root = str(world)
    dm = instantiate(cfg.data, mean=[0.5, 0.5, 0.5], std=[0.5, 0.5, 0.5], num_workers=0, image_size=[32, 64])
    assert (
        isinstance(dm, DF3DataModule) and dm.root == world and dm.val_set_names == ["eval_short", "eval_mid"]
    )
    dm.prepare_data()
    dm.setup("fit")
    assert next(iter(dm.train_dataloader()))["frames"].shape[1:] == (4, 3, 32, 64)

    real = instantiate(real_cfg)
    assert real.source == "cityscapes" and real.image_size == (768, 1536)
    real.prepare_data()  # real Cityscapes is never written
    with pytest.raises(ValueError, match="leftImg8bit_sequence/train"):
        real.setup("fit")


def test_segmentation_draws_any_labelled_frame_when_asked(world):
    """label_frames="any": stage-1 items come from every labelled frame of a snippet, not only the 20th."""
    from df3.data.cityscapes import CityscapesSequences

    ds = CityscapesSequences(world, "train", "segmentation", image_size=(64, 128), label_frames="any", augment=False)
    drawn = {int(ds[0]["context_frame_ids"][0]) for _ in range(40)}
    assert len(drawn) > 5 and all(ds[0]["has_label"] for _ in range(3))
    annotated = CityscapesSequences(world, "train", "segmentation", image_size=(64, 128), augment=False)
    assert {int(annotated[0]["context_frame_ids"][0]) for _ in range(5)} == {annotated[0]["annotated_frame_id"]}


@pytest.mark.parametrize("thin", [False, True], ids=["constant_classes", "thin_pole"])
def test_native_scoring_equals_downsampled_on_constant_classes_and_differs_on_a_thin_structure(tmp_path, thin):
    """data.score_at=native keeps the 32x64 label and upsamples the 8x16 logits; model resizes the label to 8x16.

    Halves of road and car (block-aligned) score the same either way; a 1-pixel pole, invisible to a nearest-neighbour
    downsampling, exists only at the native resolution, where the prediction misses it."""
    from df3.data.cityscapes import LABEL_IDS
    from df3.eval.metrics import SegmentationMetrics
    from test_data_cityscapes import H, W, write_tree

    label = np.full((H, W), LABEL_IDS["road"], np.uint8)  # blocks of 4x4 native pixels per model pixel
    label[:, W // 2:] = LABEL_IDS["car"]
    label[: H // 4] = LABEL_IDS["sky"]
    if thin:
        label[H // 4:, W // 2 + 1] = LABEL_IDS["pole"]
    root = write_tree(tmp_path / "cs", label=label)
    pred = torch.zeros(8, 16, dtype=torch.long)  # road, then car from column 10 (stripes: bilinear keeps them exact)
    pred[:, 10:] = 13
    logits = torch.nn.functional.one_hot(pred, NUM_CLASSES).permute(2, 0, 1).float()[None]  # [1, K, 8, 16]
    scores = {}
    for score_at, size in (("native", (H, W)), ("model", (8, 16))):
        dm = DF3DataModule(root, source="cityscapes", val_sets=["eval_short"], image_size=(8, 16), batch_size=2,
                           score_at=score_at)
        dm.setup("validate")
        metric = SegmentationMetrics()
        for batch in dm.val_dataloader()[0]:
            assert tuple(batch["label"].shape[-2:]) == size and tuple(batch["frames"].shape[-2:]) == (8, 16)
            metric.update(logits.expand(len(batch["label"]), -1, -1, -1), batch["label"])
        scores[score_at] = metric.compute()
    native, model = scores["native"], scores["model"]
    if not thin:
        assert native["miou"] == pytest.approx(float(model["miou"]), abs=1e-4)
        assert native["mo_miou"] == pytest.approx(float(model["mo_miou"]), abs=1e-4)
    else:
        assert float(native["per_class"]["pole"]) == 0.0 and model["per_class"]["pole"].isnan()  # missed / unseen
        assert native["miou"] < model["miou"] - 5  # an unseen class enters the mean at IoU 0


def test_score_at_is_checked():
    with pytest.raises(ValueError, match=r"data.score_at='labels'; expected one of \['native', 'model'\]"):
        DF3DataModule("/nowhere", source="cityscapes", score_at="labels")
    with pytest.raises(ValueError, match="data.score_at=native with data.augment=true"):
        DF3DataModule("/nowhere", source="cityscapes", score_at="native", augment=True)
