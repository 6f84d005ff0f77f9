"""The frames df3-predict and the planner demo stream through the forecaster: a video file (OpenCV) or a folder of
PNG / JPG frames, as RGB uint8 [H, W, 3]; what cannot be opened or decoded is a ``FrameReadError`` naming the file.

``times`` and ``read`` serve df3-predict's context steps: every frame's time in seconds (a video's own timestamps,
read with PyAV; a folder's index / fps) and the frames at chosen indices, decoded in one forward pass."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import cv2
import numpy as np

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")


class FrameReadError(OSError):
    """An input that OpenCV cannot open, or a frame it cannot decode."""


class FrameSource:
    """RGB uint8 frames [H, W, 3] of a video file (``cv2.VideoCapture``) or of a folder of PNG/JPG frames
    (sorted by name). ``fps`` is the video's (for a folder ``input_fps``, or None); ``count`` the number of frames if
    known."""

    def __init__(self, path: str | Path, max_frames: int | None = None, input_fps: float | None = None):
        self.path = Path(path).expanduser()
        self.max_frames = None if max_frames is None else int(max_frames)
        if not self.path.exists():
            raise FileNotFoundError(f"input={str(self.path)!r} does not exist (expected a video file or a folder "
                                    f"of {'/'.join(s[1:].upper() for s in FRAME_SUFFIXES)} frames)")
        self.is_folder = self.path.is_dir()
        self.fps: float | None = None
        if self.is_folder:
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
            if not self.files:
                raise FrameReadError(f"input={str(self.path)!r} is a folder with no {FRAME_SUFFIXES} frames")
            count = len(self.files)
            self.fps = None if input_fps is None else float(input_fps)
        else:
            cap = self._open()
            fps, count = cap.get(cv2.CAP_PROP_FPS), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            self.fps = float(fps) if fps and fps > 0 else None
            count = count if count > 0 else None
        self.count = count if self.max_frames is None or count is None else min(count, self.max_frames)
        self._pts: np.ndarray | None = None  # a video's frame timestamps (its stream's time base), sorted

    def times(self) -> np.ndarray:
        """Every frame's time in seconds from the first, in presentation order: a video's timestamps (demuxed with
        PyAV, nothing decoded), a folder's index / ``fps``. -> [F] float64, increasing."""
        if self.is_folder:
            if not self.fps:
                raise ValueError(f"input={str(self.path)!r} is a folder of frames, which has no timestamps: give its "
                                 "frame rate (df3-predict input_fps=)")
            return np.arange(len(self.files), dtype=np.float64) / self.fps
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                pts = [p.pts if p.pts is not None else p.dts for p in container.demux(stream) if p.size > 0]
                time_base = float(stream.time_base)
        except (av.FFmpegError, OSError, IndexError) as err:
            raise FrameReadError(f"input={str(self.path)!r}: PyAV could not read its frames' timestamps "
                                 f"({type(err).__name__}: {err})") from err
        pts = np.array(sorted(p for p in pts if p is not None), np.int64)
        if not len(pts):
            raise FrameReadError(f"input={str(self.path)!r}: no video frames with a timestamp")
        self._pts = pts
        return (pts - pts[0]).astype(np.float64) * time_base

    def read(self, indices) -> Iterator[tuple[int, np.ndarray]]:
        """(index, RGB uint8 [H, W, 3]) of each of ``indices`` (increasing, as ``times`` counts frames), in one
        forward pass: a video is decoded from its start up to the last one (PyAV), a folder reads just those."""
        indices = [int(i) for i in indices]
        if not indices:
            return
        if self.is_folder:
            for i in indices:
                bgr = cv2.imread(str(self.files[i]), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise FrameReadError(f"frame {i} of input={str(self.path)!r}: cv2.imread could not decode "
                                         f"{self.files[i].name}")
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            return
        if self._pts is None:
            self.times()
        wanted, pending = set(indices), list(indices)
        with av.open(str(self.path)) as container:
            stream = container.streams.video[0]
            try:
                for frame in container.decode(stream):
                    f = -1 if frame.pts is None else int(np.searchsorted(self._pts, int(frame.pts)))
                    if not 0 <= f < len(self._pts) or self._pts[f] != frame.pts or f not in wanted:
                        continue
                    if f != pending[0]:
                        break  # a wanted frame was skipped: named below
                    pending.pop(0)
                    yield f, frame.to_ndarray(format="rgb24")
                    if not pending:
                        return
            except av.FFmpegError as err:
                raise FrameReadError(f"input={str(self.path)!r}: frames near index {pending[0]} do not decode "
                                     f"({err})") from err
        raise FrameReadError(f"input={str(self.path)!r}: frame {pending[0]} (of {len(self._pts)} timestamps) was not "
                             "decoded; the file is damaged or truncated")

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise FrameReadError(f"cv2.VideoCapture could not open input={str(self.path)!r} (isOpened() is False): "
                                 "not a video OpenCV can decode here (no such container/codec), or not a video")
        return cap

    def __iter__(self) -> Iterator[np.ndarray]:
        limit = self.max_frames
        if self.is_folder:
            for i, file in enumerate(self.files[:limit]):
                bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise FrameReadError(f"frame {i} of input={str(self.path)!r}: cv2.imread could not decode "
                                         f"{file.name}")
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            return
        cap = self._open()
        try:
            i = 0
            while limit is None or i < limit:
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    if i == 0:
                        raise FrameReadError(f"input={str(self.path)!r}: cv2.VideoCapture opened it but could not "
                                             "decode its first frame (read() returned False)")
                    break  # end of the stream
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                i += 1
        finally:
            cap.release()
