"""Unlabeled video as forecasting clips (``data=video``): video files (PyAV) and folders of frames, time in seconds.

Stage 2 needs no labels: its feature loss compares the forecast with the frozen backbone's features of the true
next frame. So any folder of videos can train a forecaster. Three things differ from the Cityscapes reader:

- **Time is in seconds.** A context step is ``context_step_s`` (Cityscapes' 3 / 17 s by default). A clip asks for
  times t0 + k * step and takes, for each, the frame whose timestamp is nearest (``nearest_frames``), so a variable
  frame rate works and a constant one gives frame round((t0 + k * step) * fps). The protocol's frame strides are
  read in the same unit: a stride s is s * context_step_s / eval_stride seconds, so ``train_strides`` [2, 3, 4]
  at ``eval_stride`` 3 jitters the training step over 2/17, 3/17 and 4/17 s.
- **Random access.** Each file is indexed once by demuxing it without decoding (every frame's timestamp and which
  frames are keyframes), and the index is kept in ``index_dir``, keyed by the file's size and modification time.
  A clip seeks to the nearest keyframe at or before its first frame and decodes forward to the frames it needs;
  it never decodes from the start, nor seeks by frame number.
- **The split is by video**, from a hash of each source's path relative to the root (``split_sources``), and
  written to ``<index_dir>/split.json``.

Bad input is found when the sources are indexed, before an epoch starts (``index_videos``): an unreadable or
truncated file, a source shorter than the longest clip, a frame rate too low for the step, frames of another size
in a folder. ``missing='strict'`` refuses it, naming the file; ``missing='skip'`` leaves it out with one warning
that lists every source left out and why.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

from df3.data.cityscapes import (
    HORIZONS,
    IGNORE_INDEX,
    SNIPPET_AFTER,
    SNIPPET_BEFORE,
    protocol_frame_ids,
    read_image,
)
from df3.data.errors import DatasetError
from df3.data.transforms import IMAGENET_MEAN, IMAGENET_STD, ClipTransform
from df3.data.vehicle import FPS

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv")
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")
CITYSCAPES_FPS = FPS  # df3.data.vehicle's: Cityscapes' frame rate, the synthetic world's too
CITYSCAPES_STEP_S = 3 / CITYSCAPES_FPS  # Cityscapes' context step: stride 3 at 17 fps
INDEX_VERSION = 1
SPLIT_FILE = "split.json"
SCENES_SUFFIX = ".scenes.json"  # beside video X.mp4: X.scenes.json = {"scenes": [[start_s, end_s], ...]}
SEQUENCE = "000000"  # one source is one continuous run: frame ids count through it (like a long Cityscapes city)
MODES = ("forecasting", "eval")


# ---------------------------------------------------------------------------------------------------------
# Time
# ---------------------------------------------------------------------------------------------------------
def nearest_frames(times: np.ndarray, wanted: Sequence[float] | np.ndarray) -> np.ndarray:
    """The one conversion from seconds to frames: for each wanted time, the index of the frame whose timestamp is
    nearest (a tie goes to the earlier frame). times: [F] increasing seconds -> [len(wanted)] int64."""
    wanted = np.asarray(wanted, dtype=np.float64)
    if len(times) == 1:
        return np.zeros(wanted.shape, np.int64)
    right = np.clip(np.searchsorted(times, wanted, side="left"), 1, len(times) - 1)
    left = right - 1
    return np.where(wanted - times[left] <= times[right] - wanted, left, right).astype(np.int64)


def run_context_step_s(data: dict) -> float:
    """Seconds between the context frames a run trained on, from its ``data`` config: ``data.context_step_s`` for
    data=video, else ``data.eval_stride`` frames at 17 fps (Cityscapes and the synthetic world)."""
    if data.get("source") == "video":
        return float(data.get("context_step_s") or CITYSCAPES_STEP_S)
    return int(data.get("eval_stride") or 3) / CITYSCAPES_FPS


def stride_seconds(stride: float, context_step_s: float, eval_stride: int) -> float:
    """A protocol stride (frames at the reference rate, where ``eval_stride`` is one context step) in seconds."""
    return float(stride) * float(context_step_s) / int(eval_stride)


def longest_clip_s(context_step_s: float, num_context: int, num_targets: int, train_strides: Sequence[int],
                   eval_stride: int, target_strides: Sequence[int] | None = None) -> float:
    """Seconds from the first to the last frame of the longest clip read from a source: a training clip at the
    largest strides, or the mid-term protocol's num_context + 2 steps. A shorter source cannot give one."""
    behind, ahead = max(train_strides), max(target_strides or train_strides)
    train = stride_seconds((num_context - 1) * behind + num_targets * ahead, context_step_s, eval_stride)
    protocol = (num_context + max(HORIZONS.values()) - 1) * float(context_step_s)
    return max(train, protocol)


def shortest_step_s(context_step_s: float, train_strides: Sequence[int], eval_stride: int,
                    target_strides: Sequence[int] | None = None) -> float:
    """Seconds of the shortest step a clip takes: a source whose frames lie further apart would repeat frames."""
    return min(stride_seconds(s, context_step_s, eval_stride)
               for s in (*train_strides, *(target_strides or ()), eval_stride))


# ---------------------------------------------------------------------------------------------------------
# Sources and their index
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VideoIndex:
    """What a source's clips need without decoding it: every frame's timestamp, and for a video file its pts and
    keyframes (presentation order), for a frame folder its files."""

    name: str  # the path relative to the root, with '/': the source's id (items' ``city``) and its split key
    path: Path
    kind: str  # "video" | "frames"
    times: np.ndarray  # [F] float64 seconds from the first frame, increasing
    height: int
    width: int
    pts: np.ndarray | None = None  # [F] int64, the stream's time base (video)
    keyframes: np.ndarray | None = None  # [F] bool (video)
    files: tuple[str, ...] | None = None  # frame file names, sorted (frames)
    scenes: tuple[tuple[float, float], ...] | None = None  # spans (s) a clip stays within (SCENES_SUFFIX); None: all

    @property
    def duration(self) -> float:
        return float(self.times[-1]) if len(self.times) else 0.0

    @property
    def frame_interval(self) -> float:
        """Median seconds between frames."""
        return float(np.median(np.diff(self.times))) if len(self.times) > 1 else math.inf


def source_name(path: Path, root: Path) -> str:
    return Path(os.path.relpath(path, root)).as_posix()


def find_sources(root: str | Path, videos: Sequence[str] | None = None, skip: Iterable[Path] = ()) -> list[Path]:
    """Video files and frame folders: those listed in ``videos`` (paths absolute or relative to ``root``; a listed
    folder that holds no frames is searched), else every one under ``root``. Hidden entries (``.df3_index``) are
    never searched. Sorted by name."""
    root = Path(root).expanduser()
    if root.is_file():
        raise DatasetError(f"data.root={str(root)!r} is a file; expected the folder holding the videos (name single "
                           "files relative to it in data.videos)")
    skip = {Path(p).resolve() for p in skip}
    entries = [root] if videos is None else [Path(v).expanduser() if Path(v).is_absolute() else root / v
                                             for v in videos]  # fmt: skip
    found: list[Path] = []
    for entry in entries:
        if entry.is_file():
            if entry.suffix.lower() not in VIDEO_SUFFIXES:
                raise DatasetError(f"data.videos lists {entry}: not a video file (expected {', '.join(VIDEO_SUFFIXES)})"
                                   " or a folder of frames")
            found.append(entry)
            continue
        if not entry.is_dir():
            what = "data.root" if videos is None else "data.videos lists"
            raise DatasetError(f"{what} {entry}, which does not exist (expected a folder of video files "
                               f"{'/'.join(VIDEO_SUFFIXES)} and/or folders of {'/'.join(FRAME_SUFFIXES)} frames)")
        for folder, dirs, files in os.walk(entry):
            dirs[:] = sorted(d for d in dirs if not d.startswith(".") and (Path(folder) / d).resolve() not in skip)
            files = [f for f in files if not f.startswith(".")]
            found += [Path(folder) / f for f in sorted(files) if Path(f).suffix.lower() in VIDEO_SUFFIXES]
            if any(Path(f).suffix.lower() in FRAME_SUFFIXES for f in files):
                found.append(Path(folder))
    return sorted(set(found), key=lambda p: source_name(p, root))


def _stamp(path: Path) -> dict:
    """What the cached index of ``path`` is keyed by: size and modification time (of every frame, for a folder)."""
    if path.is_file():
        st = path.stat()
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    digest = hashlib.sha1()
    for f in _frame_files(path):
        st = (path / f).stat()
        digest.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return {"frames": digest.hexdigest()}


def _frame_files(folder: Path) -> list[str]:
    return sorted(f for f in os.listdir(folder) if not f.startswith(".") and Path(f).suffix.lower() in FRAME_SUFFIXES)


def _index_video(path: Path) -> dict:
    """Demux ``path`` without decoding; check that it is whole (the count and duration its container declares)
    and that its last group of pictures decodes. Raises DatasetError naming the file and what is wrong."""
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError) as err:
        raise DatasetError(f"{path}: unreadable ({err.__class__.__name__}: {err}); a truncated .mp4 loses its "
                           "index (moov) and cannot be opened") from err
    with container:
        if not container.streams.video:
            raise DatasetError(f"{path}: no video stream")
        stream = container.streams.video[0]
        packets = []
        try:
            for packet in container.demux(stream):
                pts = packet.pts if packet.pts is not None else packet.dts
                if pts is not None and packet.size > 0:
                    packets.append((int(pts), bool(packet.is_keyframe)))
        except av.FFmpegError as err:
            raise DatasetError(f"{path}: truncated or damaged after {len(packets)} frames ({err})") from err
        if not packets:
            raise DatasetError(f"{path}: no video frames")
        packets.sort()
        pts = np.array([p for p, _ in packets], np.int64)
        if len(np.unique(pts)) != len(pts):
            raise DatasetError(f"{path}: frames with the same timestamp; expected one frame per timestamp")
        keyframes = np.array([k for _, k in packets], bool)
        if not keyframes[0]:
            raise DatasetError(f"{path}: the first frame is not a keyframe, so the stream cannot be decoded from it")
        time_base = stream.time_base
        times = (pts - pts[0]).astype(np.float64) * float(time_base)
        interval = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
        declared_count = int(stream.frames or 0)
        if declared_count > len(pts):
            raise DatasetError(f"{path}: truncated, {len(pts)} of the {declared_count} frames its container declares")
        declared = (float(stream.duration * time_base) if stream.duration else
                    container.duration / 1e6 if container.duration and len(container.streams) == 1 else None)
        if declared is not None and times[-1] + 2 * interval + 1e-3 < declared:
            raise DatasetError(f"{path}: truncated, its frames end at {times[-1]:.2f} s of the {declared:.2f} s its "
                               "container declares")
        width, height = stream.codec_context.width, stream.codec_context.height
        last_key = int(pts[np.flatnonzero(keyframes)[-1]])
        try:  # the last group of pictures decodes: a file cut inside a frame shows here
            container.seek(last_key, stream=stream, backward=True, any_frame=False)
            decoded = {int(frame.pts) for frame in container.decode(stream) if frame.pts is not None}
        except av.FFmpegError as err:
            raise DatasetError(f"{path}: truncated or damaged, its last frames do not decode ({err})") from err
        tail = set(pts[pts >= last_key].tolist())
        if not tail <= decoded:
            raise DatasetError(f"{path}: truncated or damaged, {len(tail - decoded)} of its last {len(tail)} frames "
                               "do not decode")
    return {"kind": "video", "time_base": [time_base.numerator, time_base.denominator], "pts": pts.tolist(),
            "keyframes": np.flatnonzero(keyframes).tolist(), "height": height, "width": width}


def _index_frames(folder: Path) -> dict:
    """Check every frame of a folder (a whole image, one size); raises DatasetError naming the first that is not."""
    files = _frame_files(folder)
    sizes = {}
    for f in files:
        try:
            with Image.open(folder / f) as image:
                sizes[f] = image.size  # (W, H)
                image.verify()  # PNG: every chunk and checksum, so a truncated file is found here
        except Exception as err:  # PIL raises many types for a bad file
            raise DatasetError(f"{folder / f}: unreadable or truncated image ({err})") from err
    first = sizes[files[0]]
    other = [f for f in files if sizes[f] != first]
    if other:
        w, h = sizes[other[0]]
        raise DatasetError(f"{folder}: frames of another size, {len(other)} of {len(files)}: {folder / other[0]} is "
                           f"{w}x{h} but {folder / files[0]} is {first[0]}x{first[1]}; a folder is one camera")
    return {"kind": "frames", "files": files, "height": first[1], "width": first[0]}


def index_source(path: Path, root: Path, index_dir: Path, frames_fps: float) -> VideoIndex:
    """The index of one source, read from ``index_dir`` when its size and mtime match, else built and stored
    (a bad source is stored too, with its error, and raised as DatasetError naming it)."""
    name = source_name(path, root)
    cache = index_dir / f"{hashlib.sha1(name.encode()).hexdigest()[:16]}.json"
    stamp = _stamp(path)
    record = None
    if cache.is_file():
        try:
            record = json.loads(cache.read_text())
        except (OSError, ValueError):
            record = None
        if not record or record.get("version") != INDEX_VERSION or record.get("name") != name \
                or record.get("stamp") != stamp:
            record = None
    if record is None:
        record = {"version": INDEX_VERSION, "name": name, "stamp": stamp, "error": None}
        try:
            record.update(_index_video(path) if path.is_file() else _index_frames(path))
        except DatasetError as err:
            record["error"] = str(err)
        _write_json(cache, record)
    if record["error"]:
        raise DatasetError(record["error"])
    if record["kind"] == "frames":
        times = np.arange(len(record["files"]), dtype=np.float64) / float(frames_fps)
        return VideoIndex(name, path, "frames", times, record["height"], record["width"], files=tuple(record["files"]))
    pts = np.asarray(record["pts"], np.int64)
    time_base = Fraction(*record["time_base"])
    keyframes = np.zeros(len(pts), bool)
    keyframes[record["keyframes"]] = True
    times = (pts - pts[0]).astype(np.float64) * float(time_base)
    return VideoIndex(name, path, "video", times, record["height"], record["width"], pts=pts, keyframes=keyframes,
                      scenes=read_scenes(path))


def read_scenes(path: Path) -> tuple[tuple[float, float], ...] | None:
    """The scenes of video ``path`` from ``<stem>.scenes.json`` beside it (None without one): the spans, in
    seconds from its first frame, that a clip stays within, so that no clip spans a cut (an edited video, or
    recordings joined into one file). Raises DatasetError naming the file when it is not such a list."""
    sidecar = path.with_name(path.stem + SCENES_SUFFIX)
    if not path.is_file() or not sidecar.is_file():
        return None
    try:
        spans = json.loads(sidecar.read_text())["scenes"]
        scenes = tuple((float(a), float(b)) for a, b in spans)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DatasetError(f"{sidecar}: expected {{\"scenes\": [[start_s, end_s], ...]}} ({err.__class__.__name__}: "
                           f"{err})") from err
    bad = [s for s in scenes if not 0 <= s[0] < s[1]]
    if not scenes or bad:
        raise DatasetError(f"{sidecar}: expected one or more scenes [start_s, end_s] with 0 <= start_s < end_s; got "
                           f"{bad[0] if bad else 'none'}")
    return scenes


def _write_json(path: Path, value: dict) -> None:
    """Written whole or not at all (a temporary file renamed into place), so processes may share the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(value, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------------------
# Split
# ---------------------------------------------------------------------------------------------------------
def split_key(name: str) -> float:
    """A source's place in [0, 1), from a hash of its relative path: the same on every machine and run."""
    return int(hashlib.sha1(name.encode()).hexdigest()[:12], 16) / 16**12


def split_sources(names: Sequence[str], val_fraction: float) -> dict[str, list[str]]:
    """Train and val by source: val when ``split_key(name) < val_fraction``. With two sources or more and
    0 < val_fraction < 1, neither split is left empty (the source nearest the boundary moves)."""
    if not 0 <= val_fraction <= 1:
        raise ValueError(f"data.val_fraction={val_fraction}: expected a share in [0, 1]")
    keys = {n: split_key(n) for n in names}
    val = {n for n, k in keys.items() if k < val_fraction}
    if len(keys) >= 2 and 0 < val_fraction < 1:
        if not val:
            val = {min(keys, key=keys.get)}
        elif len(val) == len(keys):
            val.discard(max(keys, key=keys.get))
    return {"train": sorted(n for n in keys if n not in val), "val": sorted(val)}


@dataclass
class VideoSet:
    """The indexed sources of a root, by split, and what was left out (``index_videos``)."""

    root: Path
    index_dir: Path
    splits: dict[str, list[VideoIndex]]
    skipped: dict[str, str]  # source name -> why


def index_videos(root: str | Path, *, videos: Sequence[str] | None = None, index_dir: str | Path | None = None,
                 frames_fps: float = 17.0, val_fraction: float = 0.2, min_duration_s: float = 0.0,
                 min_step_s: float = math.inf, missing: str = "skip") -> VideoSet:
    """Index every source (cached in ``index_dir``, default ``<root>/.df3_index``), leave out or refuse the bad
    ones (``missing``: 'skip' or 'strict'), split the rest by source and write ``<index_dir>/split.json``.

    Bad: unreadable or truncated; frames of another size in a folder; shorter than ``min_duration_s`` (the longest
    clip, ``longest_clip_s``); frames further apart than ``min_step_s`` (the shortest step a clip takes)."""
    if missing not in ("strict", "skip"):
        raise ValueError(f"data.missing={missing!r}; expected 'strict' or 'skip'")
    root = Path(root).expanduser()
    index_dir = root / ".df3_index" if index_dir is None else Path(index_dir).expanduser()
    paths = find_sources(root, videos, skip=[index_dir])
    if not paths:
        raise DatasetError(f"no video files ({', '.join(VIDEO_SUFFIXES)}) or folders of frames "
                           f"({', '.join(FRAME_SUFFIXES)}) under data.root={str(root)!r}")
    sources, skipped = [], {}
    for path in paths:
        name = source_name(path, root)
        try:
            source = index_source(path, root, index_dir, frames_fps)
            if source.duration < min_duration_s:
                raise DatasetError(f"{path}: {source.duration:.2f} s of frames ({len(source.times)}), shorter than "
                                   f"one clip ({min_duration_s:.2f} s from first to last frame)")
            if source.frame_interval > min_step_s + 1e-9:
                raise DatasetError(f"{path}: frames {source.frame_interval:.3f} s apart (median), more than the "
                                   f"shortest step a clip takes ({min_step_s:.3f} s): its frames would repeat")
        except DatasetError as err:
            if missing == "strict":
                raise DatasetError(f"{err} (data.missing=strict; data.missing=skip leaves such sources out)") from None
            skipped[name] = str(err)
            continue
        sources.append(source)
    if skipped:
        msg = (f"left out {len(skipped)} of {len(paths)} video sources under {root} (data.missing=skip):\n"
               + "\n".join(f"  {why}" for why in skipped.values()))  # fmt: skip
        log.warning(msg)
        warnings.warn(msg, stacklevel=2)
    if not sources:
        raise DatasetError(f"no usable video sources under {root}: all {len(paths)} were left out")
    split = split_sources([s.name for s in sources], val_fraction)
    _write_json(index_dir / SPLIT_FILE, {"version": INDEX_VERSION, "root": str(root), "val_fraction": val_fraction,
                                         **split, "skipped": skipped})
    by_name = {s.name: s for s in sources}
    return VideoSet(root, index_dir, {k: [by_name[n] for n in v] for k, v in split.items()}, skipped)


# ---------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------
MAX_OPEN = 8  # open files per process (each holds a decoder and its threads); the least recently read closes
_OPEN_READERS: OrderedDict[int, weakref.ref] = OrderedDict()  # id(reader) -> reader, least recently read first
_INHERITED: list = []  # decoders a forked process found open: kept, never freed there (see _close_before_fork)


def _close_before_fork() -> None:
    """A forked DataLoader worker must not inherit an open decoder: freeing it there waits forever on the decoder
    threads of the parent, which the child does not have. So every open file is closed before a fork, and reopened
    on its next read."""
    for ref in list(_OPEN_READERS.values()):
        if (reader := ref()) is not None:
            reader.close()
    _OPEN_READERS.clear()


os.register_at_fork(before=_close_before_fork)


class VideoReader:
    """Frames of one source by frame id (presentation order), decoded from the nearest keyframe at or before
    each run of wanted frames. ``decoded`` counts the frames decoded (a measure of how much seeking saves)."""

    def __init__(self, source: VideoIndex):
        self.source = source
        self.decoded = 0
        self._container = None
        self._pid = None

    def _open(self):
        if self._container is None or self._pid != os.getpid():  # a DataLoader worker opens its own
            if self._container is not None:
                _INHERITED.append(self._container)
            self._container, self._pid = av.open(str(self.source.path)), os.getpid()
            while len(_OPEN_READERS) >= MAX_OPEN:
                _, ref = _OPEN_READERS.popitem(last=False)
                if (reader := ref()) is not None:
                    reader.close()
            _OPEN_READERS[id(self)] = weakref.ref(self)
        _OPEN_READERS.move_to_end(id(self))
        return self._container

    def close(self) -> None:
        if self._container is not None:
            if self._pid == os.getpid():
                self._container.close()
            else:
                _INHERITED.append(self._container)
        self._container = None
        _OPEN_READERS.pop(id(self), None)

    def __getstate__(self):
        return {**self.__dict__, "_container": None, "_pid": None}

    def read(self, frame_ids: Sequence[int]) -> list[np.ndarray]:
        """RGB uint8 [H, W, 3] (the indexed size) of each of ``frame_ids``, in that order."""
        src = self.source
        wanted = sorted({int(f) for f in frame_ids})
        if wanted[0] < 0 or wanted[-1] >= len(src.times):
            raise IndexError(f"{src.path}: frames {wanted[0]}..{wanted[-1]} asked of {len(src.times)}")
        if src.kind == "frames":
            got = {f: read_image(src.path / src.files[f]) for f in wanted}
        else:
            got = self._decode(wanted)
        return [got[int(f)] for f in frame_ids]

    def _decode(self, wanted: list[int]) -> dict[int, np.ndarray]:
        src = self.source
        key_ids = np.flatnonzero(src.keyframes)
        container = self._open()
        stream = container.streams.video[0]
        got: dict[int, np.ndarray] = {}
        position = -1  # the last frame decoded since the last seek
        for f in wanted:
            if f in got:
                continue
            key = int(key_ids[np.searchsorted(key_ids, f, side="right") - 1])
            if key > position or f <= position:  # f's keyframe lies past what was decoded: seek to it
                try:
                    container.seek(int(src.pts[key]), stream=stream, backward=True, any_frame=False)
                except av.FFmpegError as err:
                    raise DatasetError(f"{src.path}: cannot seek to {src.times[key]:.3f} s ({err})") from err
                frames = container.decode(stream)
            position = self._decode_until(frames, f, wanted, got)
            if f not in got:
                raise DatasetError(f"{src.path}: frame {f} ({src.times[f]:.3f} s) of its index was not decoded after "
                                   "seeking to its keyframe; the file changed since it was indexed, or is damaged")
        return got

    def _decode_until(self, frames, target: int, wanted: list[int], got: dict) -> int:
        """Decode from ``frames`` until frame ``target``, keeping every wanted frame passed; -> the last frame id."""
        src = self.source
        need = set(wanted)
        try:
            for frame in frames:
                self.decoded += 1
                if frame.pts is None:
                    continue
                f = int(np.searchsorted(src.pts, int(frame.pts)))
                if f >= len(src.pts) or src.pts[f] != frame.pts:
                    continue  # not a frame of the index (e.g. before the stream's first)
                if f in need:
                    # one scaling thread: swscale's pool, once started, hangs a forked DataLoader worker
                    got[f] = frame.to_ndarray(format="rgb24", width=src.width, height=src.height, threads=1)
                if f >= target:
                    return f
        except av.FFmpegError as err:
            raise DatasetError(f"{src.path}: frames near {src.times[target]:.3f} s do not decode ({err})") from err
        raise DatasetError(f"{src.path}: the stream ended before frame {target} ({src.times[target]:.3f} s) of its "
                           "index; the file changed since it was indexed, or is damaged")


# ---------------------------------------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------------------------------------
class VideoClips(Dataset):
    """Unlabeled forecasting clips of indexed sources, in the Cityscapes reader's item layout.

    Each source (each of its scenes, ``read_scenes``) is cut into segments of about one Cityscapes snippet (29
    protocol strides, 29/17 s by default; at least the longest clip): one item per segment, like one Cityscapes
    snippet. A scene shorter than the longest clip gives none.

    - ``forecasting``: T context + K target frames, a stride drawn from ``train_strides`` (read in seconds,
      ``stride_seconds``) and a start on a random frame of the segment.
    - ``eval``: the protocol of ``horizon`` (``protocol_frame_ids``, in seconds), scored on the frame at
      num_context + 2 steps into the segment, so t+1 and t+3 score the same frame as in Cityscapes.

    Items: the keys of ``CityscapesSequences``' (``frames``, ``target_frames``, ``label`` all IGNORE_INDEX with
    ``has_label`` False, ``context_frame_ids``, ``target_frame_ids`` (frame numbers in the source),
    ``annotated_frame_id`` (the segment's scored frame), ``stride``, ``city`` the source's name, ``sequence``
    '000000'), plus ``context_times`` [T] and ``target_times`` [K] float64: the frames' own timestamps (s).
    """

    def __init__(
        self,
        sources: Sequence[VideoIndex],
        mode: str = "forecasting",
        horizon: str | None = None,
        context_step_s: float = CITYSCAPES_STEP_S,
        image_size: Sequence[int] = (128, 128),
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        num_context: int = 4,
        train_strides: Sequence[int] = (2, 3, 4),
        eval_stride: int = 3,
        augment: bool | None = None,
        target_strides: Sequence[int] | None = None,
        crop_scale: Sequence[float] = (0.5, 1.0),
        flip_prob: float = 0.5,
        num_targets: int = 1,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r} for unlabeled video; expected one of {list(MODES)} (no labels: "
                             "no segmentation mode)")
        if mode == "eval" and horizon not in HORIZONS:
            raise ValueError(f"mode 'eval' needs horizon in {sorted(HORIZONS)}, got {horizon!r}")
        if not context_step_s > 0:
            raise ValueError(f"data.context_step_s={context_step_s}: expected a positive number of seconds")
        if not sources:
            raise DatasetError(f"no video sources for mode {mode!r}")
        self.sources = list(sources)
        self.mode, self.horizon = mode, horizon
        self.context_step_s, self.eval_stride = float(context_step_s), int(eval_stride)
        self.num_context, self.num_targets = int(num_context), int(num_targets)
        self.train_strides = tuple(int(s) for s in train_strides)
        self.target_strides = None if target_strides is None else tuple(int(s) for s in target_strides)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        if augment is None:
            augment = mode == "forecasting"
        self.augment = bool(augment)
        self.transform = ClipTransform(self.image_size, mean, std, self.augment, crop_scale, flip_prob)
        self.readers = [VideoReader(s) for s in self.sources]
        longest = longest_clip_s(self.context_step_s, self.num_context, self.num_targets, self.train_strides,
                                 self.eval_stride, self.target_strides)
        segment = max(stride_seconds(SNIPPET_BEFORE + SNIPPET_AFTER, self.context_step_s, self.eval_stride), longest)
        self.segments: list[tuple[int, float, float]] = []  # (source, start s, end s)
        for i, source in enumerate(self.sources):
            if source.duration < longest:
                raise DatasetError(f"{source.path}: {source.duration:.2f} s, shorter than one clip ({longest:.2f} s); "
                                   "index_videos leaves such sources out")
            scenes = [(a, min(b, source.duration)) for a, b in (source.scenes or [(0.0, source.duration)])]
            scenes = [(a, b) for a, b in scenes if b - a >= longest - 1e-9]  # a shorter scene gives no clip
            if not scenes:
                raise DatasetError(f"{source.path}: no scene of its {SCENES_SUFFIX} is as long as one clip "
                                   f"({longest:.2f} s)")
            for a, b in scenes:
                count = max(1, int((b - a) // segment))
                edges = np.linspace(a, b, count + 1)
                self.segments += [(i, float(s), float(e)) for s, e in zip(edges[:-1], edges[1:])]

    def __len__(self) -> int:
        return len(self.segments)

    def scored_time(self, index: int) -> float:
        """The time of segment ``index``'s scored frame: num_context + 2 steps after its start (t+1 and t+3 alike)."""
        return self.segments[index][1] + (self.num_context + max(HORIZONS.values()) - 1) * self.context_step_s

    def clip_times(self, index: int, rng: np.random.Generator) -> tuple[list[float], list[float], int]:
        """(context times, target times, stride) of item ``index``, in seconds from the source's first frame."""
        source, start, end = self.segments[index]
        step = self.context_step_s
        if self.mode == "eval":  # the Cityscapes protocol with its stride in seconds
            context, targets = protocol_frame_ids(self.scored_time(index), self.horizon, step, self.num_context)
            return context, targets, self.eval_stride
        stride = int(rng.choice(self.train_strides))
        ahead = stride if self.target_strides is None else int(rng.choice(self.target_strides))
        behind_s = stride_seconds(stride, step, self.eval_stride)
        ahead_s = stride_seconds(ahead, step, self.eval_stride)
        span = (self.num_context - 1) * behind_s + self.num_targets * ahead_s
        # The clip starts on a frame, drawn uniformly among the segment's frames that leave room for the span (as
        # the Cityscapes reader draws its first frame); a uniform time would give the end frames half a share.
        times = self.sources[source].times
        first, last = np.searchsorted(times, [start - 1e-6, max(start, end - span) + 1e-6], side="left")
        t0 = float(times[first + int(rng.integers(0, max(1, last - first)))])
        context = [t0 + behind_s * k for k in range(self.num_context)]
        return context, [context[-1] + ahead_s * (k + 1) for k in range(self.num_targets)], stride

    def __getitem__(self, index: int) -> dict:
        source_id = self.segments[index][0]
        source = self.sources[source_id]
        # torch's RNG is seeded per worker and per epoch by the DataLoader, so draws differ across workers.
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        context_t, target_t, stride = self.clip_times(index, rng)
        ids = nearest_frames(source.times, context_t + target_t).tolist()
        images = self.readers[source_id].read(ids)
        params = self.transform.params(images[0].shape[:2], rng)
        frames, _ = self.transform.apply(images, None, params)
        T = len(context_t)
        return {
            "frames": frames[:T],
            "target_frames": frames[T:],
            "label": torch.full(self.image_size, IGNORE_INDEX, dtype=torch.int64),
            "has_label": False,
            "context_frame_ids": torch.tensor(ids[:T], dtype=torch.int64),
            "target_frame_ids": torch.tensor(ids[T:], dtype=torch.int64),
            "annotated_frame_id": int(nearest_frames(source.times, [self.scored_time(index)])[0]),
            "stride": stride,
            "city": source.name,
            "sequence": SEQUENCE,
            "context_times": torch.from_numpy(source.times[ids[:T]].copy()),
            "target_times": torch.from_numpy(source.times[ids[T:]].copy()),
        }

    def __repr__(self) -> str:
        horizon = f", horizon={self.horizon!r}" if self.horizon else ""
        return (f"VideoClips(sources={len(self.sources)}, mode={self.mode!r}{horizon}, clips={len(self)}, "
                f"context_step_s={self.context_step_s:.4f}, image_size={self.image_size}, augment={self.augment})")


def loader_throughput(loader: DataLoader, batches: int = 30, warmup: int = 3) -> dict:
    """Frames/s (and clips/s) a forecasting loader yields, after ``warmup`` batches; printed in one line."""
    def endless():
        while True:
            yield from loader

    stream = endless()
    for _ in range(warmup):  # worker start-up and first reads are not throughput
        next(stream)
    clips = frames = 0
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(stream)
        clips += batch["frames"].shape[0]
        frames += batch["frames"].shape[0] * (batch["frames"].shape[1] + batch["target_frames"].shape[1])
    elapsed = time.perf_counter() - start
    result = {"clips": clips, "frames": frames, "seconds": elapsed, "frames_per_s": frames / elapsed,
              "clips_per_s": clips / elapsed}
    print(f"video forecasting batches frames {tuple(batch['frames'].shape)} + target_frames "
          f"{tuple(batch['target_frames'].shape)}: {frames} frames ({clips} clips) in {elapsed:.2f} s = "
          f"{result['frames_per_s']:.1f} frames/s, {result['clips_per_s']:.1f} clips/s (batch_size="
          f"{loader.batch_size}, num_workers={loader.num_workers})")
    return result
