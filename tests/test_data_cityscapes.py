"""The Cityscapes reader on small Cityscapes-layout trees written here with real PNGs."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from df3.data.cityscapes import (
    CLASS_NAMES,
    IGNORE_INDEX,
    MOVING_CLASS_IDS,
    NUM_CLASSES,
    PALETTE,
    CityscapesSequences,
    protocol_frame_ids,
)
from df3.data.errors import DatasetError
from df3.data.transforms import denormalize

H, W = 32, 64
# The official table (cityscapesscripts labels.py), written out independently of the reader's.
OFFICIAL = {7: 0, 8: 1, 11: 2, 12: 3, 13: 4, 17: 5, 19: 6, 20: 7, 21: 8, 22: 9, 23: 10, 24: 11, 25: 12, 26: 13,
            27: 14, 28: 15, 31: 16, 32: 17, 33: 18}  # fmt: skip
# (city, sequence, annotated frame): frankfurt is one long run, two annotated frames in sequence 000000.
SNIPPETS = [("aachen", "000000", 19), ("aachen", "000001", 19), ("frankfurt", "000000", 294),
            ("frankfurt", "000000", 576)]  # fmt: skip


def label_ids_pattern() -> np.ndarray:
    """Every labelId 0..33 in one column each (void ids too), then road."""
    label = np.full((H, W), 7, np.uint8)
    label[:, :34] = np.arange(34, dtype=np.uint8)
    return label


def frame_image(frame: int) -> np.ndarray:
    """Channel R encodes the absolute frame number, so tests can tell which frames were read."""
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = frame % 256
    image[..., 1] = 100
    return image


def write(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), image)


def write_tree(root: Path, split: str = "val", image_fn=frame_image, label=None) -> Path:
    label = label_ids_pattern() if label is None else label
    for city, seq, a in SNIPPETS:
        for f in range(a - 19, a + 11):
            write(
                root / "leftImg8bit_sequence" / split / city / f"{city}_{seq}_{f:06d}_leftImg8bit.png",
                image_fn(f),
            )
        write(root / "gtFine" / split / city / f"{city}_{seq}_{a:06d}_gtFine_labelIds.png", label)
    return root


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    return write_tree(tmp_path_factory.mktemp("cityscapes"))


def read_frame_numbers(frames: torch.Tensor) -> list[int]:
    # frames: [T, 3, H, W] normalised -> the frame number (mod 256) each one encodes
    red = denormalize(frames, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))[:, 0] * 255
    return [int(round(v)) for v in red.mean(dim=(1, 2)).tolist()]


def test_constants():
    assert NUM_CLASSES == len(CLASS_NAMES) == len(PALETTE) == 19 and IGNORE_INDEX == 255
    assert [CLASS_NAMES[i] for i in MOVING_CLASS_IDS] == ["person", "rider", "car", "truck", "bus", "train",
                                                          "motorcycle", "bicycle"]  # fmt: skip


def test_protocol_frame_ids():
    assert protocol_frame_ids(19, "short") == ([7, 10, 13, 16], [19])
    assert protocol_frame_ids(19, "mid") == ([1, 4, 7, 10], [13, 16, 19])
    assert protocol_frame_ids(294, "mid") == ([276, 279, 282, 285], [288, 291, 294])
    with pytest.raises(ValueError, match=r"'long'.*\['mid', 'short'\]"):
        protocol_frame_ids(19, "long")


@pytest.mark.parametrize("horizon", ["short", "mid"])
def test_eval_frame_ids_including_a_long_continuous_run(tree, horizon):
    ds = CityscapesSequences(tree, "val", "eval", horizon=horizon, image_size=(H, W))
    assert [(s.city, s.sequence, s.annotated) for s in ds.snippets] == SNIPPETS
    for (city, seq, a), item in zip(SNIPPETS, ds):
        context, targets = protocol_frame_ids(a, horizon)
        assert item["context_frame_ids"].tolist() == context
        assert item["target_frame_ids"].tolist() == targets
        assert item["frames"].shape == (4, 3, H, W) and item["frames"].dtype == torch.float32
        assert item["target_frames"].shape == (len(targets), 3, H, W)
        assert read_frame_numbers(item["frames"]) == [f % 256 for f in context]
        assert read_frame_numbers(item["target_frames"]) == [f % 256 for f in targets]
        assert (item["city"], item["sequence"], item["annotated_frame_id"]) == (city, seq, a)
        assert item["label"].shape == (H, W) and item["label"].dtype == torch.int64 and item["has_label"]
    short = {19: [7, 10, 13, 16], 294: [282, 285, 288, 291], 576: [564, 567, 570, 573]}
    if horizon == "short":
        assert [ds[i]["context_frame_ids"].tolist() for i in (0, 2, 3)] == list(short.values())


def test_label_ids_map_to_train_ids_and_void_to_ignore(tree):
    label = CityscapesSequences(tree, "val", "segmentation", image_size=(H, W))[0]["label"]
    for k in range(34):
        expected = OFFICIAL.get(k, IGNORE_INDEX)
        assert torch.all(label[:, k] == expected), (k, label[0, k].item(), expected)


def test_label_train_ids_preferred(tmp_path):
    root = write_tree(tmp_path)
    write(
        root / "gtFine/val/aachen/aachen_000000_000019_gtFine_labelTrainIds.png", np.full((H, W), 5, np.uint8)
    )
    ds = CityscapesSequences(root, "val", "segmentation", image_size=(H, W))
    assert len(ds) == len(SNIPPETS)  # one snippet per annotated frame, not one per file
    assert torch.all(ds[0]["label"] == 5)
    assert not torch.all(ds[1]["label"] == 5)


def test_segmentation_item(tree):
    item = CityscapesSequences(tree, "val", "segmentation", image_size=(16, 32))[2]
    assert item["frames"].shape == (1, 3, 16, 32) and "target_frames" not in item
    assert item["context_frame_ids"].tolist() == [294] and item["label"].shape == (16, 32)


def test_forecasting_samples_stay_in_the_snippet(tree):
    torch.manual_seed(0)
    ds = CityscapesSequences(tree, "val", "forecasting", image_size=(H, W), augment=False)
    strides = set()
    for _ in range(25):
        for snippet, item in zip(ds.snippets, ds):
            ids = item["context_frame_ids"].tolist() + item["target_frame_ids"].tolist()
            stride = ids[1] - ids[0]
            strides.add(stride)
            assert np.all(np.diff(ids) == stride) and item["stride"] == stride
            assert snippet.annotated - 19 <= ids[0] and ids[-1] <= snippet.annotated + 10
            assert read_frame_numbers(torch.cat([item["frames"], item["target_frames"]])) == [
                f % 256 for f in ids
            ]
            assert item["has_label"] == (ids[-1] == snippet.annotated)
            if not item["has_label"]:
                assert torch.all(item["label"] == IGNORE_INDEX)
    assert strides == {2, 3, 4}


def test_forecasting_rollout_targets_follow_the_context_one_stride_apart(tree):
    torch.manual_seed(0)
    ds = CityscapesSequences(tree, "val", "forecasting", image_size=(H, W), augment=False, num_targets=3)
    for _ in range(10):
        for snippet, item in zip(ds.snippets, ds):
            context, targets = item["context_frame_ids"].tolist(), item["target_frame_ids"].tolist()
            assert len(context) == 4 and len(targets) == 3 and item["target_frames"].shape[0] == 3
            assert np.all(np.diff(context + targets) == item["stride"])
            assert snippet.annotated - 19 <= context[0] and targets[-1] <= snippet.annotated + 10
    with pytest.raises(ValueError, match="num_targets=6 do not fit"):  # 9 frames at stride 4 span 32 > 29
        CityscapesSequences(tree, "val", "forecasting", image_size=(H, W), num_targets=6)


def stripes_label() -> np.ndarray:
    """Asymmetric stripes of labelIds (trainIds 0..7) and a different top half, so a flip or crop shows."""
    ids = list(OFFICIAL)
    label = np.full((H, W), ids[7], np.uint8)
    x = 0
    for k, w in enumerate([3, 5, 7, 9, 11, 13, 16]):
        label[:, x : x + w] = ids[k]
        x += w
    label[: H // 2, : W // 3] = ids[6]
    return label


def label_seen_in_image(frames: torch.Tensor, label: torch.Tensor) -> float:
    """Share of pixels where the trainId encoded in the image (R = 30 * trainId) equals the label."""
    # frames: [T, 3, H, W], label: [H, W]
    red = denormalize(frames[-1], (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))[0] * 255
    return (torch.round(red / 30).long() == label).float().mean().item()


def test_augmentation_is_identical_across_frames_and_label(tmp_path):
    label = stripes_label()
    train_ids = np.vectorize(OFFICIAL.get)(label).astype(np.uint8)
    image = np.stack([train_ids * 30, np.full_like(train_ids, 60), train_ids * 10], -1)
    root = write_tree(tmp_path, "train", image_fn=lambda f: image, label=label)
    torch.manual_seed(0)
    segmentation = CityscapesSequences(root, "train", "segmentation", image_size=(H, W))
    forecasting = CityscapesSequences(root, "train", "forecasting", image_size=(H, W))
    assert segmentation.augment and forecasting.augment
    crops, labelled = set(), 0
    for _ in range(40):
        item = forecasting[0]
        frames = torch.cat([item["frames"], item["target_frames"]])
        assert torch.equal(frames, frames[:1].expand_as(frames))  # one crop and flip for every frame
        if item["has_label"]:
            labelled += 1
            assert label_seen_in_image(frames, item["label"]) > 0.85
        item = segmentation[1]
        assert label_seen_in_image(item["frames"], item["label"]) > 0.85  # bilinear blurs stripe edges only
        crops.add(item["label"].numpy().tobytes())
    assert labelled > 0 and len(crops) > 20  # crops and flips really vary
    flipped = CityscapesSequences(root, "train", "segmentation", image_size=(H, W), flip_prob=1.0,
                                  crop_scale=(1.0, 1.0))[0]  # fmt: skip
    assert torch.equal(flipped["label"], torch.from_numpy(train_ids[:, ::-1].copy()).long())


def test_no_augmentation_by_default_on_val(tree):
    assert not CityscapesSequences(tree, "val", "forecasting", image_size=(H, W)).augment
    assert not CityscapesSequences(tree, "val", "eval", horizon="short", image_size=(H, W)).augment


# ----- bad input ------------------------------------------------------------------------------------------
def test_missing_root_names_expected_subfolders(tmp_path):
    with pytest.raises(DatasetError, match=r"leftImg8bit_sequence/train.*gtFine/train"):
        CityscapesSequences(tmp_path / "nowhere", "train", "segmentation")


def test_missing_frame_strict_and_skip(tmp_path):
    root = write_tree(tmp_path)
    gone = root / "leftImg8bit_sequence/val/aachen/aachen_000001_000025_leftImg8bit.png"
    gone.unlink()
    with pytest.raises(DatasetError, match="aachen_000001_000025_leftImg8bit.png"):
        CityscapesSequences(root, "val", "forecasting", image_size=(H, W))
    with pytest.warns(UserWarning, match="skipped 1 of 4"):
        ds = CityscapesSequences(root, "val", "forecasting", image_size=(H, W), missing="skip")
    assert ds.num_skipped == 1 and len(ds) == 3
    # eval short only needs 7, 10, 13, 16, 19: frame 25 is not part of its protocol
    assert len(CityscapesSequences(root, "val", "eval", horizon="short", image_size=(H, W))) == 4


def test_corrupt_png_names_its_path(tmp_path):
    root = write_tree(tmp_path)
    bad = root / "leftImg8bit_sequence/val/frankfurt/frankfurt_000000_000294_leftImg8bit.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    ds = CityscapesSequences(root, "val", "segmentation", image_size=(H, W))
    with pytest.raises(DatasetError, match=r"frankfurt_000000_000294_leftImg8bit\.png.*unreadable"):
        ds[2]


def test_label_size_mismatch_names_both_sizes(tmp_path):
    root = write_tree(tmp_path)
    write(root / "gtFine/val/aachen/aachen_000001_000019_gtFine_labelIds.png", np.zeros((16, 32), np.uint8))
    ds = CityscapesSequences(root, "val", "eval", horizon="short", image_size=(H, W))
    with pytest.raises(DatasetError, match=r"aachen_000001_000019_gtFine_labelIds\.png is 32x16.*is 64x32"):
        ds[1]


def test_unknown_mode_or_missing_horizon(tree):
    with pytest.raises(ValueError, match="horizon"):
        CityscapesSequences(tree, "val", "eval")
    with pytest.raises(ValueError, match="unknown mode 'train'"):
        CityscapesSequences(tree, "val", "train")
