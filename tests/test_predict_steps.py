"""df3-predict's context steps: which input frames are pushed (nearest timestamps to t0 + k * context_step_s), what
stream.json records of them, and the inputs refused.

One tiny untrained forecasting checkpoint (data.eval_stride 3: a 3/17 s step) on a 34 fps video written by OpenCV,
so a step of 2/17 s is every 4th frame and 0.1 s falls between frames (3.4 frames)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from df3.cli.predict import predict
from df3.data.video import run_context_step_s
from df3.deploy.frames import FrameSource
from test_stream import moving_shapes, save_forecasting_checkpoint, tiny_cfg, write_video

FPS, NUM_FRAMES = 34.0, 24  # 23/34 s from the first frame to the last


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("predict_steps")


@pytest.fixture(scope="module")
def checkpoint(tmp) -> Path:
    save_forecasting_checkpoint(tiny_cfg(tmp), tmp / "ck" / "forecaster.ckpt")
    return tmp / "ck" / "forecaster.ckpt"


@pytest.fixture(scope="module")
def video(tmp) -> Path:
    return write_video(tmp / "shapes34.mp4", moving_shapes(NUM_FRAMES), fps=FPS)


def run(tmp: Path, checkpoint: Path, name: str, **cfg) -> dict:
    return predict({"checkpoint": str(checkpoint), "output": str(tmp / name), "progress": False, "video": False,
                    **cfg})


def expected(step_s: float) -> list[int]:
    """round(k * step * fps) for every step up to the last frame's time."""
    steps = int(np.floor((NUM_FRAMES - 1) / FPS / step_s + 1e-9)) + 1
    return [round(k * step_s * FPS) for k in range(steps)]


@pytest.mark.parametrize("step, step_s", [("2/17", 2 / 17), (0.1, 0.1), (None, 3 / 17)])
def test_the_pushed_frames_are_those_nearest_each_step(tmp, checkpoint, video, step, step_s):
    report = run(tmp, checkpoint, f"steps_{step_s:.4f}", input=str(video), context_step_s=step)
    indices = [f["source_index"] for f in report["frames"]]
    assert indices == expected(step_s)
    assert indices == {2 / 17: [0, 4, 8, 12, 16, 20], 0.1: [0, 3, 7, 10, 14, 17, 20], 3 / 17: [0, 6, 12, 18]}[step_s]
    assert [f["index"] for f in report["frames"]] == list(range(len(indices)))  # the stream counts pushed frames
    assert [f["time_s"] for f in report["frames"]] == pytest.approx([i / FPS for i in indices], abs=1e-4)
    written = json.loads((tmp / f"steps_{step_s:.4f}" / "stream.json").read_text())
    assert written["context_step_s"] == pytest.approx(step_s) and written["input_fps"] == pytest.approx(FPS)
    assert written["input_frames"] == NUM_FRAMES and written["fps"] == pytest.approx(1 / step_s)


def test_every_frame_pushes_all_frames_and_writes_only_pushed_ones(tmp, checkpoint, video):
    report = run(tmp, checkpoint, "every", input=str(video), context_step_s="every_frame")
    assert report["context_step_s"] == "every_frame" and report["fps"] == pytest.approx(FPS)
    assert [f["source_index"] for f in report["frames"]] == list(range(NUM_FRAMES))
    run(tmp, checkpoint, "written", input=str(video), context_step_s="2/17", video=True, max_frames=5)
    cap = cv2.VideoCapture(str(tmp / "written" / "prediction.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5  # the first 5 pushed frames, not the 17 input frames they span
    cap.release()


def test_the_read_frames_are_the_decoded_ones(video):
    source = FrameSource(video)
    source.times()
    every = list(FrameSource(video))  # OpenCV, frame by frame
    for i, frame in source.read([0, 7, 20]):
        assert frame.shape == every[i].shape and np.abs(frame.astype(int) - every[i]).mean() < 3


def test_a_frame_folder_takes_its_times_from_input_fps(tmp, checkpoint):
    folder = tmp / "frames"
    folder.mkdir()
    for i, f in enumerate(moving_shapes(NUM_FRAMES)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    report = run(tmp, checkpoint, "folder", input=str(folder), input_fps=FPS, context_step_s="2/17")
    assert [f["source_index"] for f in report["frames"]] == expected(2 / 17) and report["input_fps"] == FPS
    default = run(tmp, checkpoint, "folder17", input=str(folder), context_step_s="2/17")  # 17 fps: every 2nd
    assert [f["source_index"] for f in default["frames"]] == list(range(0, NUM_FRAMES, 2))


def test_a_checkpoints_own_step():
    assert run_context_step_s({"source": "synthetic", "eval_stride": 3}) == pytest.approx(3 / 17)
    assert run_context_step_s({"source": "cityscapes", "eval_stride": 2}) == pytest.approx(2 / 17)
    assert run_context_step_s({"source": "video", "eval_stride": 3, "context_step_s": 0.25}) == 0.25


@pytest.mark.parametrize("value", [0, -0.1, "abc", True, float("nan"), "1/0"])
def test_a_bad_step_is_refused_by_name_before_the_model_loads(tmp, video, value):
    with pytest.raises(ValueError, match=r"context_step_s=.*expected a positive number of seconds"):
        run(tmp, tmp / "no.ckpt", "bad", input=str(video), context_step_s=value)
    assert not (tmp / "bad").exists()


def test_a_step_shorter_than_the_frame_interval_or_input_fps_with_a_video_is_refused(tmp, video):
    with pytest.raises(ValueError, match=r"context_step_s=0.0100 s .*shorter than .*frame interval, 0.0294 s"):
        run(tmp, tmp / "no.ckpt", "short", input=str(video), context_step_s=0.01)
    with pytest.raises(ValueError, match=r"input_fps=25 is for a folder of frames, but input=.* is a video"):
        run(tmp, tmp / "no.ckpt", "fps", input=str(video), input_fps=25)
