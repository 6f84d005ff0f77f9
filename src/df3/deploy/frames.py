"""The frames df3-predict and the planner demo stream through the forecaster: a video file (OpenCV) or a folder of
PNG / JPG frames, as RGB uint8 [H, W, 3]; what cannot be opened or decoded is a ``FrameReadError`` naming the file."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")


class FrameReadError(OSError):
    """An input that OpenCV cannot open, or a frame it cannot decode."""


class FrameSource:
    """RGB uint8 frames [H, W, 3] of a video file (``cv2.VideoCapture``) or of a folder of PNG/JPG frames
    (sorted by name). ``fps`` is the video's (None for a folder); ``count`` the number of frames if known."""

    def __init__(self, path: str | Path, max_frames: int | None = None):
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
        else:
            cap = self._open()
            fps, count = cap.get(cv2.CAP_PROP_FPS), int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            self.fps = float(fps) if fps and fps > 0 else None
            count = count if count > 0 else None
        self.count = count if self.max_frames is None or count is None else min(count, self.max_frames)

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
