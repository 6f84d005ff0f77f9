"""The exported streaming step on onnxruntime: frames in, class maps and forecasts out, with numpy only.

``OnnxStream`` is ``df3.deploy.stream.StreamingForecaster`` without torch: it checks each frame, resizes it to the
export's ``image_size`` as the training loader does, runs the step (``df3.deploy.export.StreamStep``: normalise,
windows, encode, context state, forecasts, read-out in one call), holds the state between calls and resizes the
class maps back to the input's size. It imports numpy and onnxruntime; OpenCV only for a frame that is not already
at the export's ``image_size`` (the loader's own ``cv2.resize``, so that the pixels are the ones torch sees).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# NumPy only at import (OpenCV when called): the runner stays torch-free
from df3.utils.motion import gray_windows, motion_cells

ARTIFACT_VERSION = 1  # df3.deploy.export.ARTIFACT_VERSION: the metadata and state layout this runner reads
SIZE_CHANGE_POLICIES = ("resize", "reject")
TIMING_KEYS = ("preprocess", "step", "postprocess", "total")


class FrameSizeError(ValueError):
    """A frame whose size differs from the stream's first frame, with ``on_size_change=reject``."""


@dataclass
class OnnxResult:
    """What ``OnnxStream.push`` returns for one frame (``StreamResult``'s fields, as numpy arrays).

    ``segmentation`` and ``forecast_segmentations[h]``: [H, W] uint8 trainIds at the input frame's size;
    ``logits`` and ``forecast_logits[h]``: [K, H', W'] class scores at the export's ``image_size``; ``features`` and
    ``forecasts[h]``: L1 tokens [nw, N, C]. The forecasts are empty while warming up. ``timings`` in ms:
    preprocess, step (the graph), postprocess, total.
    """

    frame_index: int
    ready: bool
    message: str
    input_size: tuple[int, int]
    segmentation: np.ndarray
    logits: np.ndarray
    features: np.ndarray
    forecasts: dict[int, np.ndarray] = field(default_factory=dict)
    forecast_segmentations: dict[int, np.ndarray] = field(default_factory=dict)
    forecast_logits: dict[int, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    actions: np.ndarray | None = None


def resize_frame(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``df3.data.transforms.apply_to_image`` on the full frame: area when shrinking, bilinear when enlarging."""
    if tuple(image.shape[:2]) == tuple(size):
        return np.ascontiguousarray(image)
    import cv2  # only for frames that are not at the export's size

    shrink = size[0] * size[1] < image.shape[0] * image.shape[1]
    return np.ascontiguousarray(cv2.resize(np.ascontiguousarray(image), (size[1], size[0]),
                                           interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR))


def _nearest_index(dst: int, src: int) -> np.ndarray:
    # cv2.INTER_NEAREST's source index of each destination pixel: floor(x * src / dst) (its 1 / (dst / src))
    return np.minimum(np.floor(np.arange(dst) * (1.0 / (dst / src))).astype(np.int64), src - 1)


def resize_labels(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Class maps [..., H, W] to ``size`` by nearest neighbour, exactly as ``cv2.resize(INTER_NEAREST)``."""
    h, w = labels.shape[-2:]
    if (h, w) == tuple(size):
        return labels
    return labels[..., _nearest_index(size[0], h)[:, None], _nearest_index(size[1], w)[None]]


def as_rgb_uint8(frame: np.ndarray) -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        what = (f"shape {frame.shape} dtype {frame.dtype}" if isinstance(frame, np.ndarray)
                else type(frame).__name__)
        raise ValueError(f"push(frame): expected a numpy [H, W, 3] uint8 RGB array, got {what}")
    return frame


def read_metadata(session) -> dict:
    """The ``df3`` metadata of an exported step (``StreamStep.metadata``)."""
    props = session.get_modelmeta().custom_metadata_map
    if "df3" not in props:
        raise ValueError("this ONNX file has no df3 metadata: it was not written by df3-export")
    meta = json.loads(props["df3"])
    if meta.get("artifact_version") != ARTIFACT_VERSION:
        raise ValueError(f"artifact_version={meta.get('artifact_version')} of this ONNX file; this runner reads "
                         f"{ARTIFACT_VERSION}: export it again with this df3 (df3-export)")
    return meta


class OnnxStream:
    """The exported streaming step fed one frame at a time (``StreamingForecaster.push``'s contract).

    Args:
        path: an ONNX file written by ``df3-export``.
        providers: onnxruntime execution providers (default: CUDA where onnxruntime has it, then the CPU).
        threads: onnxruntime's intra-op threads (None: its default).
        on_size_change: a frame whose size differs from the stream's first one is ``resize``d to it or
            ``reject``ed (``FrameSizeError``).
    """

    def __init__(self, path: str | Path, providers: Sequence[str] | None = None, threads: int | None = None,
                 on_size_change: str = "resize"):
        import onnxruntime as ort

        if on_size_change not in SIZE_CHANGE_POLICIES:
            raise ValueError(f"on_size_change={on_size_change!r}; expected one of {SIZE_CHANGE_POLICIES}")
        self.path = Path(path).expanduser()
        if not self.path.is_file():
            raise FileNotFoundError(f"onnx={str(self.path)!r} does not exist (write it with df3-export)")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        if providers is None:
            available = ort.get_available_providers()
            providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
        self.session = ort.InferenceSession(str(self.path), options, providers=list(providers))
        meta = read_metadata(self.session)
        self.meta = meta
        self.image_size = tuple(meta["image_size"])
        self.horizons = tuple(meta["horizons"])
        self.num_context = int(meta["num_context"])
        self.action_conditioned = bool(meta["action_conditioned"])
        self.action_shape = tuple(meta["action_shape"]) if self.action_conditioned else None
        self.state_shapes = {name: tuple(shape) for name, shape in meta["state"].items()}
        self.pixel_flow = meta.get("pixel_flow")  # model.pixel_flow: the graph takes the prior as an input
        self.window = tuple(meta["window"])
        self.window_origins = [tuple(o) for o in meta.get("window_origins") or [[0, 0]]]
        self.on_size_change = on_size_change
        self.reset()

    def reset(self) -> None:
        """Start a new stream: the empty state (zeros, count 0), frame index 0, no reference frame size."""
        self.state = {name: (np.zeros(shape, np.int64) if name == "count" else np.zeros(shape, np.float32))
                      for name, shape in self.state_shapes.items()}
        self.frame_index = 0
        self.frame_size: tuple[int, int] | None = None
        self.previous_windows: np.ndarray | None = None  # model.pixel_flow: the last frame's luminance windows

    def prior(self, frame: np.ndarray) -> np.ndarray:
        """``model.pixel_flow``'s input [nw, hw, 2] from the previous frame's windows and this frame's (uint8 RGB at
        ``image_size``), as ``StreamingForecaster.pixel_prior`` computes it (``df3.utils.motion.motion_cells``);
        zeros for the first frame (the stream is warming up: its forecasts are dropped)."""
        (h, w), patch = self.window, int(self.meta["patch_size"])
        current = gray_windows(frame, self.window, self.window_origins)  # [nw, h, w]
        previous, self.previous_windows = self.previous_windows, current
        if previous is None:
            return np.zeros((len(self.window_origins), (h // patch) * (w // patch), 2), np.float32)
        return motion_cells(previous, current, patch, self.pixel_flow)

    @property
    def ready(self) -> bool:
        return int(self.state["count"]) == self.num_context

    def _check_size(self, image: np.ndarray) -> np.ndarray:
        size = (int(image.shape[0]), int(image.shape[1]))
        if self.frame_size is None:
            self.frame_size = size
        elif size != self.frame_size:
            what = (f"frame {self.frame_index} is {size[0]}x{size[1]} (HxW), but the stream's frames are "
                    f"{self.frame_size[0]}x{self.frame_size[1]}")
            if self.on_size_change == "reject":
                raise FrameSizeError(f"{what} (on_size_change=reject)")
            import cv2  # only when a frame changes size

            image = cv2.resize(image, (self.frame_size[1], self.frame_size[0]), interpolation=cv2.INTER_AREA)
        return image

    def step_action(self, action) -> np.ndarray | None:
        """One action per forecast step: [A] (held for every step) or [steps, A] -> [steps, A] float32."""
        if not self.action_conditioned:
            if action is not None:
                raise ValueError("push(action=...): this export is of the paper's forecaster (model=df3); it takes "
                                 "no actions")
            return None
        steps, dims = self.action_shape
        if action is None:
            raise ValueError(f"push(frame, action=...): this export is action-conditioned (model=df3_actions); give "
                             f"the ego's action of the next steps ({', '.join(self.meta['action_names'])})")
        a = np.asarray(action, dtype=np.float32)
        if a.ndim == 1:
            a = np.broadcast_to(a, (steps, a.shape[0]))
        if a.shape != (steps, dims):
            raise ValueError(f"push(action=...) of shape {np.asarray(action).shape}; expected [{steps}, {dims}] (one "
                             f"action per forecast step up to t+{steps}) or [{dims}] held for every step")
        return np.ascontiguousarray(a)

    def push(self, frame: np.ndarray, action=None) -> OnnxResult:
        """Add one RGB frame [H, W, 3] uint8; return its segmentation and, once T frames are in, the forecasts."""
        t0 = time.perf_counter()
        actions = self.step_action(action)
        image = self._check_size(as_rgb_uint8(frame))
        size = (int(image.shape[0]), int(image.shape[1]))
        feeds = {"frame": resize_frame(image, self.image_size), **self.state}
        if self.pixel_flow:
            feeds["prior"] = self.prior(feeds["frame"])
        if actions is not None:
            feeds["action"] = actions
        t1 = time.perf_counter()
        labels, logits, features, *state = self.session.run(None, feeds)
        t2 = time.perf_counter()
        self.state = dict(zip(self.state_shapes, state))
        maps = resize_labels(labels, size)  # [S, H, W]
        ready = self.ready
        hs = self.horizons if ready else ()
        have = int(self.state["count"])
        message = (f"forecasting {', '.join(f't+{h}' for h in self.horizons)}" if ready
                   else f"warming up: {have}/{self.num_context} frames")
        result = OnnxResult(
            frame_index=self.frame_index, ready=ready, message=message, input_size=size, segmentation=maps[0],
            logits=logits[0], features=features[0], forecasts={h: features[i + 1] for i, h in enumerate(hs)},
            forecast_segmentations={h: maps[i + 1] for i, h in enumerate(hs)},
            forecast_logits={h: logits[i + 1] for i, h in enumerate(hs)}, actions=actions,
        )  # fmt: skip
        t3 = time.perf_counter()
        result.timings = {k: 1e3 * v for k, v in zip(TIMING_KEYS, (t1 - t0, t2 - t1, t3 - t2, t3 - t0))}
        self.frame_index += 1
        return result

    def run(self, frames: Iterable[np.ndarray], actions: Iterable | None = None) -> Iterator[OnnxResult]:
        """``push`` every frame of an iterable (with its action, from an iterable of them), yielding each result."""
        actions = iter(actions) if actions is not None else None
        for frame in frames:
            yield self.push(frame, None if actions is None else next(actions))

    def describe(self) -> dict:
        m = self.meta
        return {"runtime": "onnx", "onnx": str(self.path), "providers": self.session.get_providers(),
                "image_size": m["image_size"], "window": m["window"], "stride": m["stride"],
                "num_windows": m["num_windows"], "num_context": self.num_context, "horizons": list(self.horizons),
                "context_attention": m["context_attention"], "action_conditioned": self.action_conditioned}
