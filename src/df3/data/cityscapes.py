"""Cityscapes video snippets in the official layout, and the DINO-Foresight frame-index protocol.

Layout (real Cityscapes, and the synthetic world written by `df3.data.synthetic`):

    {root}/leftImg8bit_sequence/{split}/{city}/{city}_{seq:06d}_{frame:06d}_leftImg8bit.png
    {root}/gtFine/{split}/{city}/{city}_{seq:06d}_{frame:06d}_gtFine_labelIds.png   (or _labelTrainIds)
    {root}/gtFine_sequence/{split}/...                                               (optional, every frame)
    {root}/vehicle_sequence/{split}/{city}/{city}_{seq:06d}_{frame:06d}_vehicle.json (read with actions=True)
    {root}/disparity/, camera/, depth/, normals/ {split}/{city}/...          (read with targets; df3.data.depth_normals)

Each annotated frame `a` in gtFine defines one snippet, frames a-19 .. a+10, with absolute frame numbers,
so long continuous runs (several annotated frames under one sequence number) index like any other city.
`gtFine_sequence` is not part of real Cityscapes: the synthetic world writes labels of every frame there
when asked to (`label_all_frames`), so that forecasting-mode targets that are not the annotated frame can
carry labels without being mistaken for annotated frames. With ``actions=True`` every forecasting and eval item
also carries the ego's action of each step (df3.data.vehicle: displacement and heading change per step).
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from df3.data.depth_normals import (
    CAMERA_DIR,
    DENSE_TARGETS,
    DEPTH_DIR,
    DEPTH_SOURCES,
    DISPARITY_DIR,
    NORMALS_DIR,
    SEQUENCE,
    camera_name,
    depth_name,
    disparity_name,
    normals_name,
    read_disparity_depth,
    read_normals,
    read_pseudo_depth,
)
from df3.data.errors import DatasetError
from df3.data.transforms import IMAGENET_MEAN, IMAGENET_STD, ClipTransform, apply_to_label
from df3.data.vehicle import FPS, VEHICLE_DIR, read_vehicle, spanned_frames, step_actions, vehicle_name

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------------------
# Label set (cityscapesscripts/helpers/labels.py)
# ---------------------------------------------------------------------------------------------------------
NUM_CLASSES = 19
IGNORE_INDEX = 255

CLASS_NAMES: tuple[str, ...] = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign", "vegetation",
    "terrain", "sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle",
)  # fmt: skip

# RGB colour of each trainId, as in cityscapesscripts.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153), (153, 153, 153),
    (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152), (70, 130, 180), (220, 20, 60),
    (255, 0, 0), (0, 0, 142), (0, 0, 70), (0, 60, 100), (0, 80, 100), (0, 0, 230), (119, 11, 32),
)  # fmt: skip

# labelId of each trainId (index = trainId).
TRAIN_ID_TO_LABEL_ID: tuple[int, ...] = (
    7,
    8,
    11,
    12,
    13,
    17,
    19,
    20,
    21,
    22,
    23,
    24,
    25,
    26,
    27,
    28,
    31,
    32,
    33,
)

# labelIds by class name, for writers (the synthetic world writes labelIds, never trainIds).
LABEL_IDS: dict[str, int] = {
    "unlabeled": 0, "ego vehicle": 1, "rectification border": 2, "out of roi": 3, "static": 4,
    "dynamic": 5, "ground": 6, "parking": 9, "rail track": 10, "guard rail": 14, "bridge": 15,
    "tunnel": 16, "polegroup": 18, "caravan": 29, "trailer": 30,
    **{name: label_id for name, label_id in zip(CLASS_NAMES, TRAIN_ID_TO_LABEL_ID)},
}  # fmt: skip

# Moving-object classes scored by MO-mIoU: person, rider, car, truck, bus, train, motorcycle, bicycle.
MOVING_CLASS_IDS: tuple[int, ...] = tuple(range(11, 19))

LABEL_ID_TO_TRAIN_ID = np.full(256, IGNORE_INDEX, dtype=np.uint8)
for _train_id, _label_id in enumerate(TRAIN_ID_TO_LABEL_ID):
    LABEL_ID_TO_TRAIN_ID[_label_id] = _train_id

# ---------------------------------------------------------------------------------------------------------
# Protocol
# ---------------------------------------------------------------------------------------------------------
SNIPPET_BEFORE = 19  # the annotated frame is the 20th of a 30-frame snippet
SNIPPET_AFTER = 10
HORIZONS: dict[str, int] = {"short": 1, "mid": 3}  # horizon -> number of forecast steps
MODES = ("segmentation", "forecasting", "eval")


def protocol_frame_ids(
    annotated: int, horizon: str, stride: int = 3, num_context: int = 4
) -> tuple[list[int], list[int]]:
    """The one place that defines the evaluation protocol (DINO-Foresight): which absolute frames are context
    and which are forecast, ending on the annotated frame `annotated`. Mid-term is autoregressive, so its
    targets are every intermediate step.

    short: context a-12, a-9, a-6, a-3 -> [a];  mid: context a-18, a-15, a-12, a-9 -> [a-6, a-3, a].
    """
    if horizon not in HORIZONS:
        raise ValueError(f"unknown horizon {horizon!r}; expected one of {sorted(HORIZONS)}")
    steps = HORIZONS[horizon]
    target_ids = [annotated - stride * (steps - 1 - k) for k in range(steps)]
    first_target = target_ids[0]
    context_ids = [first_target - stride * (num_context - k) for k in range(num_context)]
    return context_ids, target_ids


# ---------------------------------------------------------------------------------------------------------
# Index
# ---------------------------------------------------------------------------------------------------------
_LABEL_RE = re.compile(
    r"^(?P<city>.+)_(?P<seq>\d{6})_(?P<frame>\d{6})_gtFine_(?P<kind>labelIds|labelTrainIds)\.png$"
)


@dataclass(frozen=True)
class Snippet:
    """One annotated frame and the 30-frame snippet around it (frame numbers absolute)."""

    city: str
    sequence: str
    annotated: int
    label_path: Path

    @property
    def frame_ids(self) -> range:
        return range(self.annotated - SNIPPET_BEFORE, self.annotated + SNIPPET_AFTER + 1)


def frame_name(city: str, sequence: str, frame: int) -> str:
    return f"{city}_{sequence}_{frame:06d}_leftImg8bit.png"


def label_name(city: str, sequence: str, frame: int, train_ids: bool = False) -> str:
    kind = "labelTrainIds" if train_ids else "labelIds"
    return f"{city}_{sequence}_{frame:06d}_gtFine_{kind}.png"


def _check_root(root: Path, split: str) -> None:
    expected = [root / "leftImg8bit_sequence" / split, root / "gtFine" / split]
    missing = [p for p in expected if not p.is_dir()]
    if missing:
        raise DatasetError(
            f"Cityscapes root {root} is missing {', '.join(str(p) for p in missing)}; expected the official "
            f"layout {root}/leftImg8bit_sequence/{split}/<city>/<city>_<seq>_<frame>_leftImg8bit.png and "
            f"{root}/gtFine/{split}/<city>/<city>_<seq>_<frame>_gtFine_labelIds.png. Point the data root "
            f"(data=cityscapes paths.cityscapes_root=/path, or CITYSCAPES_ROOT) at the folder holding both, "
            f"or use data=synthetic."
        )


def _scan_labels(folder: Path) -> dict[tuple[str, str, int], Path]:
    """(city, seq, frame) -> label path under `folder/{city}/`, preferring _labelTrainIds over _labelIds."""
    found: dict[tuple[str, str, int], Path] = {}
    if not folder.is_dir():
        return found
    for city_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
        for name in sorted(os.listdir(city_dir)):
            m = _LABEL_RE.match(name)
            if m is None or m["city"] != city_dir.name:
                continue
            key = (m["city"], m["seq"], int(m["frame"]))
            if m["kind"] == "labelTrainIds" or key not in found:
                found[key] = city_dir / name
    return found


def index_snippets(root: str | Path, split: str) -> list[Snippet]:
    """Every annotated frame of `split`, sorted by (city, sequence, frame)."""
    root = Path(root)
    _check_root(root, split)
    labels = _scan_labels(root / "gtFine" / split)
    if not labels:
        raise DatasetError(
            f"no annotated frames under {root / 'gtFine' / split}: expected files named "
            f"<city>/<city>_<seq 6 digits>_<frame 6 digits>_gtFine_labelIds.png (or _labelTrainIds.png)"
        )
    return [Snippet(city, seq, frame, path) for (city, seq, frame), path in sorted(labels.items())]


# ---------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------
def read_image(path: Path) -> np.ndarray:
    """RGB uint8 [H, W, 3]; a missing or corrupt file raises naming its path."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        state = "does not exist" if not Path(path).exists() else "is unreadable or not a valid image"
        raise DatasetError(f"cannot read frame {path}: the file {state}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_train_ids(path: Path) -> np.ndarray:
    """trainIds uint8 [H, W] from a _labelIds (mapped with the official table) or _labelTrainIds file."""
    label = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if label is None:
        state = "does not exist" if not Path(path).exists() else "is unreadable or not a valid image"
        raise DatasetError(f"cannot read label map {path}: the file {state}")
    if label.ndim != 2:
        raise DatasetError(
            f"label map {path} has shape {label.shape}; expected a single-channel id image [H, W]"
        )
    if Path(path).name.endswith("_labelTrainIds.png"):
        return label.astype(np.uint8)
    return LABEL_ID_TO_TRAIN_ID[np.minimum(label, 255)]


# ---------------------------------------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------------------------------------
class CityscapesSequences(Dataset):
    """Cityscapes-layout video snippets in one of three modes.

    - `segmentation`: the annotated frame and its label (trains task queries).
    - `forecasting`: T context frames + 1 target frame, random start and stride (trains prediction queries);
      with `target_strides` the forecast steps take a stride of their own, drawn apart from the context's: a
      clip in which the ego goes farther or less far per step than the context shows (docs/actions.md).
    - `eval`: the protocol of `horizon` (`protocol_frame_ids`), scored on the annotated frame.

    Items: `frames` [T, 3, H, W] float32 (normalised), `target_frames` [K, 3, H, W] (not in segmentation),
    `label` [H, W] int64 (trainIds of `target_frame_ids[-1]`; all IGNORE_INDEX when `has_label` is False; with
    `native_label` at the label file's own resolution, e.g. 1024x2048, instead of `image_size`),
    `has_label`, `context_frame_ids` [T], `target_frame_ids` [K], `annotated_frame_id`, `stride` (the context's),
    `city`, `sequence`; with `actions` (forecasting and eval modes) `actions` [T - 1 + K, 2] float32: step j goes
    from frame j to frame j + 1 of context + targets (T - 1 context steps, then the K forecast steps), as
    (displacement m, heading change rad) over the frames it spans (df3.data.vehicle.aggregate); a horizontal flip
    negates the heading change. With ``targets`` (some of ``DENSE_TARGETS``) the labelled frame's depth and normals
    too, transformed as the label is (a flip negates a normal's x): ``depth`` [H, W] float32 metres (0 invalid;
    from ``depth_source``: the official disparity + camera files, or ``depth/`` pseudo-labels) and ``normals``
    [3, H, W] float32 (0 invalid), all 0 where ``has_label`` is False.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        mode: str = "forecasting",
        horizon: str | None = None,
        image_size: Sequence[int] = (768, 1536),
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        num_context: int = 4,
        train_strides: Sequence[int] = (2, 3, 4),
        eval_stride: int = 3,
        augment: bool | None = None,
        target_strides: Sequence[int] | None = None,
        crop_scale: Sequence[float] = (0.5, 1.0),
        flip_prob: float = 0.5,
        missing: str = "strict",
        label_frames: str = "annotated",
        num_targets: int = 1,
        native_label: bool = False,
        actions: bool = False,
        targets: Sequence[str] = (),
        depth_source: str = "disparity",
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
        if mode == "eval" and horizon not in HORIZONS:
            raise ValueError(f"mode 'eval' needs horizon in {sorted(HORIZONS)}, got {horizon!r}")
        if label_frames not in ("annotated", "any"):
            raise ValueError(f"unknown label_frames={label_frames!r}; expected 'annotated' or 'any'")
        if missing not in ("strict", "skip"):
            raise ValueError(f"unknown missing={missing!r}; expected 'strict' or 'skip'")
        if len(image_size) != 2:
            raise ValueError(f"image_size must be (H, W), got {image_size!r}")
        self.root = Path(root)
        self.split, self.mode, self.horizon = split, mode, horizon
        # segmentation mode, label_frames="any": each draw takes a random frame of the snippet that has a label
        # (gtFine_sequence/, written by the synthetic world's label_all_frames), not only the annotated one
        self.label_frames = label_frames
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.num_context = int(num_context)
        self.train_strides = tuple(int(s) for s in train_strides)
        self.target_strides = None if target_strides is None else tuple(int(s) for s in target_strides)
        self.eval_stride = int(eval_stride)
        # forecasting mode: the frames after the context, one stride apart (> 1 trains autoregressive rollouts)
        self.num_targets = int(num_targets)
        if self.num_targets < 1:
            raise ValueError(f"num_targets={num_targets}: expected >= 1")
        span, steps = SNIPPET_BEFORE + SNIPPET_AFTER, self.num_context + self.num_targets - 1
        if mode == "forecasting" and any(s <= 0 or steps * s > span for s in self.train_strides):
            raise ValueError(
                f"train_strides {self.train_strides} with num_context={self.num_context} and "
                f"num_targets={self.num_targets} do not fit a {span + 1}-frame snippet: need "
                f"0 < (num_context + num_targets - 1) * stride <= {span}"
            )
        if mode == "forecasting" and self.target_strides is not None and (
                not self.target_strides or min(self.target_strides) <= 0
                or (self.num_context - 1) * max(self.train_strides)
                + self.num_targets * max(self.target_strides) > span):
            raise ValueError(
                f"data.target_strides={list(self.target_strides)} with train_strides {list(self.train_strides)}, "
                f"num_context={self.num_context} and num_targets={self.num_targets} do not fit a {span + 1}-frame "
                f"snippet: need positive strides and (num_context - 1) * max(train_strides) + num_targets * "
                f"max(target_strides) <= {span}"
            )
        if augment is None:
            augment = split == "train" and mode in ("forecasting", "segmentation")
        self.augment = bool(augment)
        # scoring at the label's resolution (the DINO-Foresight protocol): the label is read as it is on disk, and
        # the logits are upsampled to it; a random crop would give every item its own size
        self.native_label = bool(native_label)
        if self.native_label and self.augment:
            raise ValueError(f"native_label=True with augment=True ({split!r} split, mode {mode!r}): labels kept at "
                             "their own resolution cannot follow a random crop; expected augment=False")
        self.transform = ClipTransform(self.image_size, mean, std, self.augment, crop_scale, flip_prob)
        self.actions = bool(actions) and mode != "segmentation"  # one frame: no step, no action
        unknown = sorted(set(targets) - set(DENSE_TARGETS))
        if unknown or depth_source not in DEPTH_SOURCES:
            raise ValueError(f"data.targets={list(targets)} / data.depth_source={depth_source!r}: expected targets "
                             f"from {list(DENSE_TARGETS)} and a depth source from {list(DEPTH_SOURCES)}")
        self.targets, self.depth_source = tuple(t for t in DENSE_TARGETS if t in targets), depth_source

        snippets = index_snippets(self.root, split)
        frames_dir = self.root / "leftImg8bit_sequence" / split
        cities = sorted({s.city for s in snippets})  # one directory listing per city, not per snippet
        self._available = {
            c: set(os.listdir(frames_dir / c)) if (frames_dir / c).is_dir() else set() for c in cities
        }
        self._sequence_labels = _scan_labels(self.root / "gtFine_sequence" / split)
        vehicle_dir = self.root / VEHICLE_DIR / split
        self._vehicles = {c: set(os.listdir(vehicle_dir / c)) if (vehicle_dir / c).is_dir() else set()
                          for c in cities} if self.actions else {}
        self._annotated_labels = {(s.city, s.sequence, s.annotated): s.label_path for s in snippets}
        self.snippets: list[Snippet] = []
        self.num_skipped = 0
        for snippet in snippets:
            absent = [f for f in self._required_frames(snippet) if frame_name(snippet.city, snippet.sequence, f)
                      not in self._available[snippet.city]]  # fmt: skip
            no_vehicle = [f for f in self._action_frames(snippet) if vehicle_name(snippet.city, snippet.sequence, f)
                          not in self._vehicles[snippet.city]] if self.actions else []  # fmt: skip
            no_dense = [p for p in self._dense_paths(snippet, snippet.annotated).values() if not p.is_file()]
            if not absent and not no_vehicle and not no_dense:
                self.snippets.append(snippet)
                continue
            if missing == "strict" and no_dense and not absent:
                raise DatasetError(
                    f"data.targets={list(self.targets)}, but the annotated frame {snippet.annotated:06d} of "
                    f"{snippet.city}_{snippet.sequence} lacks {no_dense[0]}: Cityscapes ships disparity/ and camera/ "
                    f"as packages of their own, pseudo-labels are yours to write (docs/data.md, *Depth and "
                    f"normals*); or drop the target, or missing='skip'"
                )
            if missing == "strict" and absent:
                first = frames_dir / snippet.city / frame_name(snippet.city, snippet.sequence, absent[0])
                raise DatasetError(
                    f"snippet {snippet.city}_{snippet.sequence} (annotated frame {snippet.annotated:06d}) lacks "
                    f"{len(absent)} frame(s) needed by mode {mode!r}, first {first}; pass missing='skip' to "
                    f"skip such snippets"
                )
            if missing == "strict":
                first = vehicle_dir / snippet.city / vehicle_name(snippet.city, snippet.sequence, no_vehicle[0])
                raise DatasetError(
                    f"data.actions=true, but snippet {snippet.city}_{snippet.sequence} (annotated frame "
                    f"{snippet.annotated:06d}) lacks {len(no_vehicle)} vehicle file(s) of the frames its steps "
                    f"span, first {first}: Cityscapes ships them as {VEHICLE_DIR}/ (the vehicle_sequence package); "
                    f"a synthetic world written before df3 wrote them gets them from `df3-synth root={self.root}`. "
                    f"Or set data.actions=false (an observation-only model), or missing='skip'"
                )
            self.num_skipped += 1
        if self.num_skipped:
            what = "missing frames or vehicle files" if self.actions else "missing frames"
            msg = (f"skipped {self.num_skipped} of {len(snippets)} snippets in {frames_dir} with {what} "
                   f"(missing='skip')")  # fmt: skip
            log.warning(msg)
            warnings.warn(msg, stacklevel=2)
        if not self.snippets:
            raise DatasetError(f"no complete snippets left in {frames_dir} for mode {mode!r}")

    def _required_frames(self, snippet: Snippet) -> list[int]:
        if self.mode == "segmentation":
            return [snippet.annotated]
        if self.mode == "forecasting":
            return list(snippet.frame_ids)
        context, targets = protocol_frame_ids(
            snippet.annotated, self.horizon, self.eval_stride, self.num_context
        )
        return context + targets

    def _action_frames(self, snippet: Snippet) -> range:
        """The frames whose vehicle files the items of ``snippet`` may read (``spanned_frames`` of their steps)."""
        if self.mode == "forecasting":
            return spanned_frames(list(snippet.frame_ids))
        context, targets = protocol_frame_ids(snippet.annotated, self.horizon, self.eval_stride, self.num_context)
        return spanned_frames(context + targets)

    def read_actions(self, snippet: Snippet, frame_ids: list[int]) -> torch.Tensor:
        """[len(frame_ids) - 1, 2] actions of the steps between ``frame_ids`` (df3.data.vehicle.step_actions)."""
        folder = self.root / VEHICLE_DIR / self.split / snippet.city
        odometry = {f: read_vehicle(folder / vehicle_name(snippet.city, snippet.sequence, f))
                    for f in spanned_frames(frame_ids)}
        return step_actions(odometry, frame_ids, FPS)

    def __len__(self) -> int:
        return len(self.snippets)

    def _frame_path(self, snippet: Snippet, frame: int) -> Path:
        return (self.root / "leftImg8bit_sequence" / self.split / snippet.city
                / frame_name(snippet.city, snippet.sequence, frame))  # fmt: skip

    def _dense_paths(self, snippet: Snippet, frame: int) -> dict[str, Path]:
        """The files of ``targets`` for one labelled frame: beside gtFine for the annotated frame, in the
        ``*_sequence`` trees for the others (df3.data.depth_normals)."""
        tail = "" if frame == snippet.annotated else SEQUENCE
        city, seq = snippet.city, snippet.sequence

        def path(kind: str, name) -> Path:
            return self.root / f"{kind}{tail}" / self.split / city / name(city, seq, frame)

        paths = {}
        if "depth" in self.targets and self.depth_source == "disparity":
            paths["disparity"] = path(DISPARITY_DIR, disparity_name)
            paths["camera"] = path(CAMERA_DIR, camera_name)
        elif "depth" in self.targets:
            paths["depth"] = path(DEPTH_DIR, depth_name)
        if "normals" in self.targets:
            paths["normals"] = path(NORMALS_DIR, normals_name)
        return paths

    def read_dense(self, snippet: Snippet, frame: int, frame_hw: tuple[int, int]) -> dict[str, np.ndarray]:
        """``targets`` of one labelled frame at the frame's size: depth [H, W], normals [H, W, 3]."""
        paths, out = self._dense_paths(snippet, frame), {}
        if "disparity" in paths:
            out["depth"] = read_disparity_depth(paths["disparity"], paths["camera"])
        elif "depth" in paths:
            out["depth"] = read_pseudo_depth(paths["depth"])
        if "depth" in out and out["depth"].shape != frame_hw:
            source = paths.get("disparity", paths.get("depth"))
            raise DatasetError(f"depth {source} is {out['depth'].shape[0]}x{out['depth'].shape[1]} (HxW), its frame "
                               f"{frame_hw[0]}x{frame_hw[1]}; a depth map has its frame's size")
        if "normals" in paths:
            out["normals"] = read_normals(paths["normals"], frame_hw)
        return out

    def _label_path(self, snippet: Snippet, frame: int) -> Path | None:
        key = (snippet.city, snippet.sequence, frame)
        return self._annotated_labels.get(key) or self._sequence_labels.get(key)

    def _sample_ids(self, snippet: Snippet, rng: np.random.Generator) -> tuple[list[int], list[int], int]:
        a = snippet.annotated
        if self.mode == "segmentation":
            if self.label_frames == "any":
                labelled = [f for f in snippet.frame_ids if self._label_path(snippet, f) is not None
                            and frame_name(snippet.city, snippet.sequence, f) in self._available[snippet.city]]
                a = int(rng.choice(labelled))
            return [a], [a], 0
        if self.mode == "eval":
            context, targets = protocol_frame_ids(a, self.horizon, self.eval_stride, self.num_context)
            return context, targets, self.eval_stride
        stride = int(rng.choice(self.train_strides))
        ahead = stride if self.target_strides is None else int(rng.choice(self.target_strides))
        span = (self.num_context - 1) * stride + self.num_targets * ahead  # first context frame .. last target
        first = a - SNIPPET_BEFORE + int(rng.integers(0, SNIPPET_BEFORE + SNIPPET_AFTER - span + 1))
        context = [first + stride * k for k in range(self.num_context)]
        return context, [context[-1] + ahead * (k + 1) for k in range(self.num_targets)], stride

    def __getitem__(self, index: int) -> dict:
        snippet = self.snippets[index]
        # torch's RNG is seeded per worker and per epoch by the DataLoader, so draws differ across workers.
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        context_ids, target_ids, stride = self._sample_ids(snippet, rng)
        ids = context_ids if self.mode == "segmentation" else context_ids + target_ids
        paths = [self._frame_path(snippet, f) for f in ids]
        images = [read_image(p) for p in paths]
        for path, image in zip(paths[1:], images[1:]):
            if image.shape != images[0].shape:
                raise DatasetError(
                    f"frame {path} is {image.shape[1]}x{image.shape[0]} but {paths[0]} is "
                    f"{images[0].shape[1]}x{images[0].shape[0]}: frames of a snippet must share one size"
                )
        label_path = self._label_path(snippet, target_ids[-1])
        label = None
        if label_path is not None:
            label = read_train_ids(label_path)
            frame_hw = images[ids.index(target_ids[-1])].shape[:2]
            if label.shape != frame_hw:
                raise DatasetError(
                    f"label map {label_path} is {label.shape[1]}x{label.shape[0]} (WxH) but its frame "
                    f"{self._frame_path(snippet, target_ids[-1])} is {frame_hw[1]}x{frame_hw[0]}"
                )
        params = self.transform.params(images[0].shape[:2], rng)
        frames, label_t = self.transform.apply(images, None if self.native_label else label, params)
        if self.native_label:  # no augmentation: the file's label as it is
            label_t = None if label is None else torch.from_numpy(label).long()
        if label_t is None:
            size = images[ids.index(target_ids[-1])].shape[:2] if self.native_label else self.image_size
            label_t = torch.full(size, IGNORE_INDEX, dtype=torch.int64)
        item = {
            "frames": frames[: len(context_ids)],
            "label": label_t,
            "has_label": label is not None,
            "context_frame_ids": torch.tensor(context_ids, dtype=torch.int64),
            "target_frame_ids": torch.tensor(target_ids, dtype=torch.int64),
            "annotated_frame_id": snippet.annotated,
            "stride": stride,
            "city": snippet.city,
            "sequence": snippet.sequence,
        }
        if self.mode != "segmentation":
            item["target_frames"] = frames[len(context_ids) :]
        if self.targets:
            item.update(self._dense_item(snippet, target_ids[-1], label is not None, images[ids.index(
                target_ids[-1])].shape[:2], params, tuple(label_t.shape)))
        if self.actions:
            actions = self.read_actions(snippet, context_ids + target_ids)
            if params.flip:  # the mirrored clip turns the other way
                actions[:, 1] = -actions[:, 1]
            item["actions"] = actions
        return item

    def _dense_item(self, snippet: Snippet, frame: int, labelled: bool, frame_hw: tuple[int, int],
                    params, out_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        """``depth`` [H, W] and ``normals`` [3, H, W] of the item's labelled frame, cropped, flipped and resized as
        its label is (nearest neighbour; native size with ``native_label``); zeros for a frame without a label."""
        maps = self.read_dense(snippet, frame, frame_hw) if labelled else {}
        out = {}
        for name in self.targets:
            if name not in maps:
                shape = out_hw if name == "depth" else (*out_hw, 3)
                value = np.zeros(shape, np.float32)
            elif self.native_label:
                value = maps[name]
            else:
                value = apply_to_label(maps[name], params, self.image_size)
            if name == "normals":
                if params.flip:  # the mirrored scene's surfaces face the other way along x
                    value = value * np.array([-1.0, 1.0, 1.0], np.float32)
                value = value.transpose(2, 0, 1)
            out[name] = torch.from_numpy(np.ascontiguousarray(value, np.float32))
        return out

    def __repr__(self) -> str:
        horizon = f", horizon={self.horizon!r}" if self.horizon else ""
        return (f"CityscapesSequences({str(self.root)!r}, split={self.split!r}, mode={self.mode!r}{horizon}, "
                f"snippets={len(self)}, image_size={self.image_size}, augment={self.augment})")  # fmt: skip
