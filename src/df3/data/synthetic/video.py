"""The synthetic world as video files (``df3-synth format=video``): what a robot's camera records, for
``data=video`` (df3.data.video).

Layout under the root, per split:

- ``{split}/{city}/{city}_{seq}.mp4``: one video per snippet of the snippet cities;
- ``{split}/{city}.mp4``: one long video per continuous city, its snippets one after another, with
  ``{city}.scenes.json`` beside it: the span of every snippet in seconds, so that no clip spans the cut between
  two snippets (df3.data.video reads it);
- ``df3_video.json``: the marker, written last inside the temporary tree that is renamed into place.

``fps`` samples the world's time: the world moves at 17 frames per second (speeds in metres per 1/17 s), and a
video at ``fps`` shows it at times k / fps (``plan.frame_times``), positions interpolated between the world's
frames (``plan.resample``), textures and objects the same. At 17 fps the frames are the PNG tree's, before
encoding. Encoded with PyAV's libx264 (PyAV, not OpenCV's VideoWriter: it sets the codec, its CRF and every
frame's timestamp), yuv420p as a camera's mp4 is, one encoder thread so that equal worlds give equal bytes;
``lossless``: libx264rgb at CRF 0, every decoded frame the rendered one bit for bit (to tell the codec's share of a
difference between training from video and from the PNG tree).
"""

from __future__ import annotations

import json
import os
import shutil
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from df3.data.errors import DatasetError
from df3.data.synthetic.config import FORMAT_VERSION, SyntheticCityConfig, world_dir_name, world_id
from df3.data.synthetic.plan import all_sequences, frame_times, plan_of, resample, streams
from df3.data.synthetic.render import SnippetRenderer
from df3.data.synthetic.write import rename_into_place, snippet_location
from df3.data.vehicle import FPS
from df3.data.video import SCENES_SUFFIX

VIDEO_MARKER = "df3_video.json"


def video_dir_name(cfg: SyntheticCityConfig, fps: float, lossless: bool = False) -> str:
    """``synthetic_city-<world id>-video<fps>[-lossless]``: the videos of one world at one frame rate."""
    return f"{world_dir_name(cfg)}-video{fps:g}{'-lossless' if lossless else ''}"


def snippet_frames(cfg: SyntheticCityConfig, split: str, index: int, fps: float) -> list[np.ndarray]:
    """The RGB frames [H, W, 3] uint8 of one snippet seen at ``fps``."""
    times = frame_times(fps, FPS)
    renderer = SnippetRenderer(cfg, resample(plan_of(cfg, split, index), times), streams(cfg, split, index)["textures"])
    return [renderer.frame(t)["rgb"] for t in range(len(times))]


def _encode(path: Path, snippets: list[list[np.ndarray]], fps: float, crf: int,
            lossless: bool = False) -> list[list[float]]:
    """Write the snippets' frames one after another as one mp4 -> each snippet's [first, last] time (s)."""
    rate = Fraction(fps).limit_denominator(1001)
    height, width = snippets[0][0].shape[:2]
    spans, k = [], 0
    with av.open(str(path), "w") as container:
        codec, pix_fmt, crf = ("libx264rgb", "rgb24", 0) if lossless else ("libx264", "yuv420p", crf)
        stream = container.add_stream(codec, rate=rate, options={"crf": str(int(crf)), "threads": "1"})
        stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
        stream.time_base = 1 / rate
        for frames in snippets:
            spans.append([float(k / rate), float((k + len(frames) - 1) / rate)])
            for rgb in frames:
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
                frame.pts = k
                container.mux(stream.encode(frame))
                k += 1
        container.mux(stream.encode())
    return spans


def write_videos(cfg: SyntheticCityConfig, root: str | Path, fps: float = FPS, crf: int = 17,
                 lossless: bool = False, verbose: bool = False) -> Path:
    """Write world ``cfg`` as videos at ``fps`` under ``root`` (built in ``<root>.tmp-<pid>``, renamed into place);
    a root that already holds these videos is left as it is, one that holds anything else is refused."""
    root = Path(root).expanduser().absolute()
    marker = {"format": FORMAT_VERSION, "world_id": world_id(cfg), "world": cfg.to_dict(), "fps": float(fps),
              "crf": 0 if lossless else int(crf), "lossless": bool(lossless)}
    if (root / VIDEO_MARKER).is_file():
        old = json.loads((root / VIDEO_MARKER).read_text())
        if {k: old.get(k) for k in marker} == marker:
            if verbose:
                print(f"{root} already holds these videos ({VIDEO_MARKER} matches); nothing to do")
            return root
        raise DatasetError(f"{root} holds the videos of another world or frame rate ({root / VIDEO_MARKER}); choose "
                           "another root or delete it")
    if root.exists() and any(root.iterdir()):
        raise DatasetError(f"{root} exists and is not a df3 video folder ({VIDEO_MARKER} missing); choose an empty "
                           "or new root")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f"{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        long: dict[tuple[str, str], list[list[np.ndarray]]] = {}
        files = 0
        for split, index in all_sequences(cfg):
            city, seq, _ = snippet_location(cfg, split, index)
            frames = snippet_frames(cfg, split, index, fps)
            if city in cfg.continuous_cities:
                long.setdefault((split, city), []).append(frames)
                continue
            (tmp / split / city).mkdir(parents=True, exist_ok=True)
            _encode(tmp / split / city / f"{city}_{seq}.mp4", [frames], fps, crf, lossless)
            files += 1
        for (split, city), snippets in long.items():
            (tmp / split).mkdir(parents=True, exist_ok=True)
            spans = _encode(tmp / split / f"{city}.mp4", snippets, fps, crf, lossless)
            (tmp / split / f"{city}{SCENES_SUFFIX}").write_text(json.dumps({"scenes": spans}, indent=1) + "\n")
            files += 1
        (tmp / VIDEO_MARKER).write_text(json.dumps({**marker, "sequences": dict(cfg.num_sequences)}, indent=2,
                                                   sort_keys=True) + "\n")  # fmt: skip
        rename_into_place(tmp, root, lambda: (root / VIDEO_MARKER).is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        codec = "lossless RGB" if lossless else f"crf {crf}"
        print(f"wrote {files} videos ({sum(cfg.num_sequences.values())} snippets at {fps:g} fps, {codec}) to {root}")
    return root
