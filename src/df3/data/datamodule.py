"""One LightningDataModule for every stage: real Cityscapes, the synthetic world in any reader mode, or unlabeled
video (forecasting only, df3.data.video).

Validation sets are always a list of loaders in the order of `val_sets`, so dataloader indices are stable.
Dataloader throughput: `python -m df3.cli.timing data` (df3.bench.timing).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset, default_collate, get_worker_info

from df3.data.cityscapes import IGNORE_INDEX, NUM_CLASSES, CityscapesSequences
from df3.data.depth_normals import DEPTH_ALIGNMENTS
from df3.data.synthetic import MARKER, SyntheticCityConfig, ensure_synthetic
from df3.data.synthetic.family import FAMILY_MARKER, FrameFamilyConfig, ensure_family
from df3.data.transforms import IMAGENET_MEAN, IMAGENET_STD
from df3.data.video import CITYSCAPES_STEP_S, VideoClips, VideoSet, index_videos, longest_clip_s, shortest_step_s

DATA_SOURCES = ("cityscapes", "synthetic", "synthetic_family", "video")
TRAIN_MODES = ("segmentation", "forecasting")
SCORE_AT = ("native", "model")  # validation labels at their file's resolution, or resized to data.image_size
VAL_SETS: dict[str, dict] = {  # val set name -> reader mode (and horizon)
    "segmentation": {"mode": "segmentation"},
    "eval_short": {"mode": "eval", "horizon": "short"},
    "eval_mid": {"mode": "eval", "horizon": "mid"},
}


def evenly_spaced_subset(dataset: Dataset, max_samples: int | None) -> Dataset:
    """At most `max_samples` items spread over the whole dataset (all cities), deterministic."""
    if max_samples is None or max_samples >= len(dataset):
        return dataset
    if max_samples <= 0:
        raise ValueError(f"max samples must be positive or None, got {max_samples}")
    return Subset(
        dataset, np.unique(np.linspace(0, len(dataset) - 1, max_samples).round().astype(int)).tolist()
    )


def collate(items: list[dict]) -> dict:
    """Stack tensors, keep strings as lists. In the main process (num_workers=0) tensors are stacked with
    numpy: torch's threaded copy of these batches stalls on a busy CPU (3x slower on a loaded 2-core box)."""
    if get_worker_info() is not None:
        return default_collate(items)  # workers: torch stacks straight into shared memory
    batch = {}
    for key, first in items[0].items():
        values = [item[key] for item in items]
        if isinstance(first, torch.Tensor):
            batch[key] = torch.from_numpy(np.stack([v.numpy() for v in values]))
        else:
            batch[key] = default_collate(values)
    return batch


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)  # one decode thread per worker; the workers are the parallelism


class DF3DataModule(L.LightningDataModule):
    """Train and validation loaders for a DF³ stage.

    `train_mode` picks what the training loader yields (`segmentation` for task queries, `forecasting` for
    prediction queries); `val_sets` from {segmentation, eval_short, eval_mid}. `score_at`: the resolution the
    validation sets score at, `native` (labels as on disk, the logits upsampled to them: Cityscapes' 1024x2048, as
    DINO-Foresight scores) or `model` (labels resized to `image_size` with nearest neighbour: the fast path).
    Training labels are always at `image_size`. `generate=False`: the synthetic world must already be at `root`
    (a root read from a checkpoint is never written to). `actions`: forecasting and eval items carry the ego's
    action of every step, read from Cityscapes' ``vehicle_sequence/`` (df3.data.vehicle; ``model=df3_actions``).
    ``source='video'`` reads the video files and frame folders under ``root`` (or ``videos``) with no labels: the
    ``forecasting`` train mode and the eval val sets only, a context step of ``context_step_s`` seconds, split by
    source (``val_fraction``), indexed once in ``index_dir`` (df3.data.video); the other sources ignore these keys.
    ``targets``: items also carry the labelled frame's depth and / or normals (``depth_source``: the official
    disparity or ``depth/`` pseudo-labels; df3.data.depth_normals); ``depth_alignment``: how the modules that score
    depth align a relative prediction to its label first (null for metric depth; df3.eval.dense.align_depth).
    ``source='synthetic_family'``: single labelled frames of many worlds (``family``, df3.data.synthetic.family;
    ``synthetic`` is the base world), the ``segmentation`` train mode and val set only: what pretraining reads.
    """

    def __init__(
        self,
        root: str | Path,
        source: str = "synthetic",
        synthetic: Mapping | SyntheticCityConfig | None = None,
        train_mode: str = "forecasting",
        val_sets: Sequence[str] = ("eval_short", "eval_mid"),
        image_size: Sequence[int] = (128, 128),
        num_context: int = 4,
        batch_size: int = 8,
        num_workers: int = 0,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        train_split: str = "train",
        val_split: str = "val",
        augment: bool | None = None,
        max_train_samples: int | None = None,
        max_val_samples: int | None = None,
        missing: str = "strict",
        train_strides: Sequence[int] = (2, 3, 4),
        target_strides: Sequence[int] | None = None,
        eval_stride: int = 3,
        val_batch_size: int | None = None,
        pin_memory: bool = False,
        label_frames: str = "annotated",
        num_targets: int = 1,
        score_at: str = "model",
        generate: bool = True,
        actions: bool = False,
        context_step_s: float = CITYSCAPES_STEP_S,
        val_fraction: float = 0.2,
        index_dir: str | Path | None = None,
        videos: Sequence[str] | None = None,
        frames_fps: float = 17.0,
        family: Mapping | FrameFamilyConfig | None = None,
        targets: Sequence[str] = (),
        depth_source: str = "disparity",
        depth_alignment: str | None = None,
    ) -> None:
        super().__init__()
        if depth_alignment not in DEPTH_ALIGNMENTS:
            raise ValueError(f"data.depth_alignment={depth_alignment!r}; expected one of {list(DEPTH_ALIGNMENTS)} "
                             "(null: metric depth; median or lstsq: relative pseudo-depth, aligned per sample before "
                             "scoring)")
        self.depth_alignment = depth_alignment  # read by the modules that score depth (df3.eval.dense.align_depth)
        if source not in DATA_SOURCES:
            raise ValueError(f"unknown data source {source!r}; expected one of {list(DATA_SOURCES)}")
        if train_mode not in TRAIN_MODES:
            raise ValueError(f"unknown train_mode {train_mode!r}; expected one of {list(TRAIN_MODES)}")
        if score_at not in SCORE_AT:
            raise ValueError(f"data.score_at={score_at!r}; expected one of {list(SCORE_AT)}")
        if score_at == "native" and augment:
            raise ValueError("data.score_at=native with data.augment=true: validation labels kept at their own "
                             "resolution cannot follow a random crop; set data.augment=null (training split only) "
                             "or data.score_at=model")
        self.score_at = score_at
        val_sets = [str(v) for v in val_sets]
        unknown = [v for v in val_sets if v not in VAL_SETS]
        if unknown:
            raise ValueError(f"unknown val_sets {unknown}; expected names from {list(VAL_SETS)}")
        if source == "video" and (train_mode != "forecasting" or "segmentation" in val_sets or actions or targets):
            raise ValueError(f"data=video has no labels and no odometry: train_mode forecasting, val_sets from "
                             f"eval_short / eval_mid, actions=false and no targets only (got train_mode="
                             f"{train_mode!r}, val_sets={val_sets}, actions={actions}, targets={list(targets)})")
        if source == "synthetic_family" and (train_mode != "segmentation" or set(val_sets) - {"segmentation"}):
            raise ValueError(f"data=synthetic_family holds single frames: train_mode segmentation and val_sets "
                             f"[segmentation] only (got train_mode={train_mode!r}, val_sets={val_sets})")
        self.root = Path(root).expanduser()
        self.source = source
        synthetic_source = source in ("synthetic", "synthetic_family")
        self.synthetic = SyntheticCityConfig.from_dict(synthetic) if synthetic_source else None
        self.family = FrameFamilyConfig.from_dict(family) if source == "synthetic_family" else None
        self.train_mode = train_mode
        self._val_sets = val_sets
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size or batch_size)
        self.num_workers, self.pin_memory = int(num_workers), bool(pin_memory)
        self.max_train_samples, self.max_val_samples = max_train_samples, max_val_samples
        self.train_split, self.val_split = train_split, val_split
        self.reader_kwargs = {
            "image_size": self.image_size,
            "mean": tuple(float(m) for m in mean),
            "std": tuple(float(s) for s in std),
            "num_context": int(num_context),
            "train_strides": tuple(int(s) for s in train_strides),
            "eval_stride": int(eval_stride),
            "missing": missing,
            "actions": bool(actions),
            "targets": tuple(str(t) for t in targets),
            "depth_source": str(depth_source),
        }
        self.augment = augment
        self.label_frames = label_frames  # train split, segmentation mode: "any" labelled frame per draw
        self.num_targets = int(num_targets)  # train split, forecasting mode: target frames after the context
        # train split, forecasting mode: the forecast steps' own strides (None: the context's)
        self.target_strides = None if target_strides is None else tuple(int(t) for t in target_strides)
        self.generate = bool(generate)
        self.num_classes, self.ignore_index = NUM_CLASSES, IGNORE_INDEX
        self.train_set: Dataset | None = None
        self.val_datasets: list[Dataset] | None = None
        self.video_kwargs = {"context_step_s": float(context_step_s), "val_fraction": float(val_fraction),
                             "index_dir": index_dir, "videos": None if videos is None else [str(v) for v in videos],
                             "frames_fps": float(frames_fps)}
        self.video_set: VideoSet | None = None

    @property
    def val_set_names(self) -> list[str]:
        return list(self._val_sets)

    def prepare_data(self) -> None:
        """Write the synthetic world on first use (idempotent); real Cityscapes is the user's to bring."""
        if self.source in ("synthetic", "synthetic_family"):
            self._ensure_world(verbose=True)
        if self.source == "video":  # index every source once (cached beside the data), write the split
            self._index_videos()

    def _ensure_world(self, verbose: bool = False) -> None:
        marker = MARKER if self.family is None else FAMILY_MARKER
        if not self.generate and not (self.root / marker).is_file():
            raise FileNotFoundError(
                f"data.root={str(self.root)!r} holds no synthetic world ({marker} missing), and df3 does not write "
                "data at a root read from a checkpoint (data.generate=false): pass data.root=<dir> on the command "
                "line (the world is generated there if missing)")
        if self.family is not None:
            ensure_family(self.root, self.synthetic, self.family, verbose=verbose, write=self.generate)
            return
        # with the marker: checks (and, when df3 may write here, adds vehicle_sequence/ to a world that lacks it)
        ensure_synthetic(self.root, self.synthetic, verbose=verbose, write=self.generate)

    def _index_videos(self) -> VideoSet:
        if self.video_set is None:
            kw, rk = self.video_kwargs, self.reader_kwargs
            step, strides, stride = kw["context_step_s"], rk["train_strides"], rk["eval_stride"]
            self.video_set = index_videos(
                self.root, videos=kw["videos"], index_dir=kw["index_dir"], frames_fps=kw["frames_fps"],
                val_fraction=kw["val_fraction"], missing=rk["missing"],
                min_duration_s=longest_clip_s(step, rk["num_context"], self.num_targets, strides, stride,
                                              self.target_strides),
                min_step_s=shortest_step_s(step, strides, stride, self.target_strides))
        return self.video_set

    def _video_clips(self, split: str, mode: str, **kwargs) -> VideoClips:
        sources = self._index_videos().splits.get(split)
        if sources is None:
            raise ValueError(f"data=video splits its sources into 'train' and 'val'; got split {split!r}")
        if not sources:
            raise ValueError(f"data=video: no {split!r} sources under {self.root} at data.val_fraction="
                             f"{self.video_kwargs['val_fraction']} (the split: {self.video_set.index_dir}/split.json); "
                             "with one video, set data.val_fraction=0 and stage.val_sets=[]")
        rk = self.reader_kwargs
        return VideoClips(sources, mode, context_step_s=self.video_kwargs["context_step_s"],
                          image_size=rk["image_size"], mean=rk["mean"], std=rk["std"], num_context=rk["num_context"],
                          train_strides=rk["train_strides"], eval_stride=rk["eval_stride"], **kwargs)

    def setup(self, stage: str | None = None) -> None:
        if self.source in ("synthetic", "synthetic_family"):  # cheap when the marker matches; raises on another
            self._ensure_world()
        if self.source == "video":
            if self.train_set is None and stage in (None, "fit"):
                train = self._video_clips(self.train_split, self.train_mode, augment=self.augment,
                                          num_targets=self.num_targets, target_strides=self.target_strides)
                self.train_set = evenly_spaced_subset(train, self.max_train_samples)
            if self.val_datasets is None:
                self.val_datasets = [evenly_spaced_subset(self._video_clips(self.val_split, augment=self.augment,
                                                                            **VAL_SETS[name]), self.max_val_samples)
                                     for name in self._val_sets]
            return
        if self.train_set is None and stage in (None, "fit"):
            train = CityscapesSequences(
                self.root, self.train_split, self.train_mode, augment=self.augment,
                label_frames=self.label_frames, num_targets=self.num_targets,
                target_strides=self.target_strides, **self.reader_kwargs
            )
            self.train_set = evenly_spaced_subset(train, self.max_train_samples)
        if self.val_datasets is None:
            self.val_datasets = [
                evenly_spaced_subset(
                    CityscapesSequences(
                        self.root,
                        self.val_split,
                        augment=self.augment,
                        native_label=self.score_at == "native",
                        **VAL_SETS[name],
                        **self.reader_kwargs,
                    ),
                    self.max_val_samples,
                )
                for name in self._val_sets
            ]

    def _loader(self, dataset: Dataset, batch_size: int, shuffle: bool) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.num_workers > 0,
            worker_init_fn=_worker_init if self.num_workers > 0 else None,
            collate_fn=collate,
        )

    def train_dataloader(self) -> DataLoader:
        if self.train_set is None:
            self.setup("fit")
        return self._loader(self.train_set, self.batch_size, shuffle=True)

    def val_dataloader(self) -> list[DataLoader]:
        if self.val_datasets is None:
            self.setup("validate")
        return [self._loader(d, self.val_batch_size, shuffle=False) for d in self.val_datasets]

    def test_dataloader(self) -> list[DataLoader]:
        return self.val_dataloader()
