"""The streaming forecaster on a video written by OpenCV, df3-predict end to end, and the planner hook."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest
import torch

from conftest import mixing
from df3.data.cityscapes import CLASS_NAMES
from df3.deploy.frames import FrameReadError, FrameSource
from df3.deploy.planner import CostMapPlanner
from df3.deploy.stream import FrameSizeError, StreamingForecaster, latency_summary
from df3.utils.cfg import plain
from test_pipeline import TINY, compose_train, save_module

BIN = Path(sys.executable).parent
NUM_FRAMES, H, W = 12, 64, 128
# 64x128 frames in three overlapping 64x64 windows (x = 0, 32, 64): the windows fold into the stream's batch
WINDOWED = ["window.size=[64,64]", "window.stride=[64,32]"]




def tiny_cfg(tmp: Path, *extra: str) -> dict:
    return plain(compose_train(["stage=forecasting", *TINY, *WINDOWED, f"paths.data_dir={tmp / 'data'}",
                                f"paths.output_dir={tmp / 'run'}", *extra]))


def moving_shapes(num_frames: int = NUM_FRAMES, size: tuple[int, int] = (H, W)) -> list[np.ndarray]:
    """RGB frames: a grey road, a sky, a red disc moving right and a blue box moving left."""
    frames = []
    for t in range(num_frames):
        f = np.full((*size, 3), (70, 130, 180), np.uint8)
        f[size[0] // 2 :] = (128, 128, 128)
        cv2.circle(f, (8 + 9 * t, size[0] // 2 + 8), 7, (220, 20, 20), -1)
        cv2.rectangle(f, (size[1] - 20 - 6 * t, 10), (size[1] - 6 - 6 * t, 24), (20, 20, 200), -1)
        frames.append(f)
    return frames


def write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frames[0].shape[1], frames[0].shape[0]))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def save_forecasting_checkpoint(cfg: dict, path: Path):
    """A Lightning checkpoint of an untrained ForecastingModule with a random-init segmenter (no training),
    built after seeding as ``df3.cli.runner.train`` builds it. Returns the module."""
    from df3.lit.build import build_module

    cfg = {**cfg, "stage": {**cfg["stage"], "segmenter_cfg": cfg["segmenter"]}}
    L.seed_everything(cfg["seed"], verbose=False)
    module = build_module(cfg)
    save_module(module, path)
    return module


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("stream")


@pytest.fixture(scope="module")
def video(tmp) -> Path:
    return write_video(tmp / "shapes.mp4", moving_shapes())


@pytest.fixture(scope="module")
def checkpoint_dir(tmp) -> Path:
    save_forecasting_checkpoint(tiny_cfg(tmp, "model.context_attention=frame"), tmp / "ck" / "forecaster.ckpt")
    return tmp / "ck"


def test_a_checkpoint_streams_like_the_module_it_was_saved_from(tmp):
    """The frozen backbone is not in the file: it is rebuilt from the run config (seeded like training, so that a
    random-init one comes back too); queries, fusion and segmenter come from the file."""
    module = save_forecasting_checkpoint(tiny_cfg(tmp, "model.context_attention=frame"), tmp / "rt" / "fc.ckpt")
    direct, loaded = (StreamingForecaster.from_module(module),
                      StreamingForecaster.from_checkpoint(tmp / "rt" / "fc.ckpt"))
    assert loaded.backbone is not direct.backbone and loaded.describe() == direct.describe()
    for frame in moving_shapes(5):
        a, b = direct.push(frame), loaded.push(frame)
        assert torch.equal(a.features, b.features) and torch.equal(a.segmentation, b.segmentation)
    assert b.ready and torch.allclose(a.forecasts[3], b.forecasts[3], atol=1e-6)


def tiny_stream(tmp: Path, context_attention: str, **kwargs) -> StreamingForecaster:
    torch.manual_seed(0)
    stream = StreamingForecaster.from_config(tiny_cfg(tmp, f"model.context_attention={context_attention}"), **kwargs)
    mixing(stream.backbone)  # layer scales 0.5: the frozen blocks mix tokens (timm's 1e-5 makes them identities)
    return stream


@pytest.mark.parametrize("context_attention", ["frame", "joint"])
def test_stream_warms_up_then_forecasts_like_rollout(tmp, video, context_attention):
    planner = CostMapPlanner(grid=(8, 16))
    stream = tiny_stream(tmp, context_attention, hooks=[planner])
    T, nw = stream.num_context, stream.layout.num_windows
    assert nw == 3 and stream.horizons == (1, 3)
    encoded = []
    encode = stream.backbone.encode
    stream.backbone.encode = lambda images: encoded.append(images.shape[0]) or encode(images)
    frames = list(FrameSource(video))
    results = [stream.push(f) for f in frames]
    stream.backbone.encode = encode
    assert len(frames) == NUM_FRAMES and [r.frame_index for r in results] == list(range(NUM_FRAMES))
    assert encoded == [nw] * NUM_FRAMES  # every window of every frame encoded once, in one batch
    for i, r in enumerate(results):
        assert r.segmentation.shape == (H, W) and r.input_size == (H, W)
        assert set(r.timings) == {"preprocess", "encode", "forecast", "segmentation", "hooks", "total"}
        if i < T - 1:  # warming up: says so, and forecasts nothing
            assert not r.ready and r.forecasts == {} and r.forecast_segmentations == {}
            assert r.message == f"warming up: {i + 1}/{T} frames" and set(r.hooks["cost_map"]) == {0}
        else:
            assert r.ready and set(r.forecasts) == {1, 3} and set(r.forecast_segmentations) == {1, 3}
            assert r.forecasts[1].shape == r.features.shape == (nw, stream.forecaster.num_tokens, 64)
            assert set(r.hooks["cost_map"]) == {0, 1, 3}

    # a ready frame's forecasts = the non-streaming rollout on the same T encoded frames, window by window
    for i in (T - 1, NUM_FRAMES - 1):
        windows = torch.stack([stream.preprocess(frames[j]) for j in range(i - T + 1, i + 1)], 1)  # [nw, T, 3, h, w]
        with torch.no_grad():
            context = stream.backbone.encode_context(windows)
            expected = stream.forecaster.rollout(context, 3)
        assert torch.allclose(results[i].features, context[:, -1], atol=1e-5)
        assert torch.allclose(results[i].forecasts[1], expected[:, 0], atol=1e-5)
        assert torch.allclose(results[i].forecasts[3], expected[:, 2], atol=1e-5)
        assert not torch.allclose(expected[:, 0], expected[:, 2], atol=1e-3)  # t+3 is not t+1 again
        assert not torch.allclose(expected[:, 0], context[:, -1], atol=1e-3)  # nor the last frame copied
    last = results[-1]
    assert planner.last is last.hooks["cost_map"]

    # the current segmentation = the segmenter's own sliding-window path on the same normalised image
    x = stream.preprocess(frames[-1])
    full = torch.cat([x[0], x[2]], -1)[None]  # the windows at x = 0 and 64 tile the 128-wide frame
    assert torch.equal(x[1], full[0, :, :, 32:96])  # the middle window is the overlap, batch-major order
    with torch.no_grad():
        own = stream.segmenter.segment(full, stream.window, stream.stride)[0]
    assert torch.equal(last.segmentation, own)

    stream.reset()
    again = stream.push(frames[0])
    assert again.frame_index == 0 and not again.ready and again.message == f"warming up: 1/{T} frames"


def test_push_accepts_tensors_and_resizes_to_the_training_size(tmp):
    stream = tiny_stream(tmp, "frame")
    frame = moving_shapes(1, size=(96, 192))[0]  # not the training 64x128
    a = stream.push(frame)
    b = stream.push(torch.from_numpy(frame).permute(2, 0, 1))  # uint8 [3, H, W]
    c = stream.push(torch.from_numpy(frame).permute(2, 0, 1).float() / 255)  # float in [0, 1]
    assert a.segmentation.shape == (96, 192)  # class maps come back at the input's size
    assert torch.equal(a.features, b.features) and torch.allclose(a.features, c.features, atol=1e-6)
    assert stream.preprocess(frame).shape == (3, 3, 64, 64)
    with pytest.raises(ValueError, match=r"float tensor frame must hold values in \[0, 1\]"):
        stream.push(torch.full((3, 96, 192), 2.0))
    with pytest.raises(ValueError, match=r"\[H, W, 3\] uint8 RGB, got shape \(96, 192\)"):
        stream.push(frame[..., 0])


def test_size_change_is_resized_or_rejected(tmp):
    frames = moving_shapes(3)
    small = cv2.resize(moving_shapes(4)[3], (96, 48))
    stream = tiny_stream(tmp, "frame", on_size_change="reject")
    for f in frames:
        stream.push(f)
    with pytest.raises(FrameSizeError, match=r"frame 3 is 48x96 \(HxW\), but the stream's frames are 64x128"):
        stream.push(small)
    stream = tiny_stream(tmp, "frame", on_size_change="resize")
    for f in frames:
        stream.push(f)
    r = stream.push(small)
    assert r.ready and r.input_size == (64, 128) and r.segmentation.shape == (64, 128)


def test_unreadable_inputs_name_path_and_cause(tmp):
    bad = tmp / "bad.mp4"
    bad.write_text("not a video")
    with pytest.raises(FrameReadError,
                       match=r"cv2.VideoCapture could not open input='.*bad.mp4' \(isOpened\(\) is False\)"):
        FrameSource(bad)
    with pytest.raises(FileNotFoundError, match="missing.mp4' does not exist"):
        FrameSource(tmp / "missing.mp4")
    folder = tmp / "broken_frames"
    folder.mkdir()
    for i, f in enumerate(moving_shapes(3)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    (folder / "001.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(FrameReadError, match=r"frame 1 of input=.*cv2.imread could not decode 001.png"):
        list(FrameSource(folder))
    with pytest.raises(FileNotFoundError, match="holds no forecaster.ckpt"):
        StreamingForecaster.from_checkpoint(folder)


def test_cost_map_planner_prices_free_space_obstacles_and_the_rest():
    road, car, building = (CLASS_NAMES.index(c) for c in ("road", "car", "building"))
    cls = torch.full((8, 16), building)
    cls[:, :8] = road  # left half free
    cls[:4, 8:12] = car  # an obstacle in the upper middle
    cls[0, 15] = 255  # ignore costs like "other"
    planner = CostMapPlanner(grid=(2, 4))
    cost = planner.cost_map(cls)
    assert cost.shape == (2, 4)
    assert torch.allclose(cost[:, :2], torch.zeros(2, 2))  # road
    assert cost[0, 2] == 1.0 and cost[1, 2] == 0.5  # car above, building below
    assert cost[1, 3] == 0.5 and torch.isclose(cost[0, 3], torch.tensor(0.5))
    worst = CostMapPlanner(grid=(1, 2), reduce="max").cost_map(cls)
    assert worst.tolist() == [[0.0, 1.0]]
    with pytest.raises(ValueError, match="unknown class 'lava'"):
        CostMapPlanner(free_classes=("lava",))


def test_latency_summary_counts_warmup_and_uses_ready_frames():
    recs = [{"ready": i >= 3, "timings": {k: float(i) for k in ("preprocess", "encode", "forecast", "segmentation",
                                                                  "hooks", "total")}} for i in range(13)]
    s = latency_summary(recs)
    assert s["frames"] == 13 and s["warmup_frames"] == 3 and s["ready_frames"] == 10
    assert s["total_ms_median"] == 7.5 and s["total_ms_p90"] == 11.0  # over frames 3..12


def _read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def test_df3_predict_cli_writes_video_and_stream_json(tmp, video, checkpoint_dir):
    out = tmp / "pred"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([str(BIN / "df3-predict"), f"input={video}", f"checkpoint_dir={checkpoint_dir}",
                           f"output={out}", "png=true", "progress=false", "context_step_s=every_frame",
                           f"hydra.run.dir={tmp / 'pred_run'}"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    report = json.loads((out / "stream.json").read_text())
    T = report["stream"]["num_context"]
    assert report["video"] == "prediction.mp4" and report["error"] is None and report["input_size"] == [H, W]
    assert len(report["frames"]) == NUM_FRAMES and [f["index"] for f in report["frames"]] == list(range(NUM_FRAMES))
    assert [f["ready"] for f in report["frames"]] == [False] * (T - 1) + [True] * (NUM_FRAMES - T + 1)
    s = report["summary"]
    assert s["frames"] == NUM_FRAMES and s["warmup_frames"] == T - 1 and s["total_ms_p90"] >= s["total_ms_median"] > 0
    written = _read_video(out / "prediction.mp4")
    assert len(written) == NUM_FRAMES and written[0].shape == (H, 3 * W, 3)  # now | t+1 | t+3
    pngs = sorted((out / "frames").glob("*.png"))
    assert len(pngs) == NUM_FRAMES
    first, last = cv2.imread(str(pngs[0])), cv2.imread(str(pngs[-1]))
    assert first[:, W:].mean() < 0.5 * last[:, W:].mean()  # the warm-up tiles are dimmed, the ready ones are not


def save_readout_checkpoint(cfg: dict, path: Path) -> Path:
    """A Lightning checkpoint of an untrained stage=readout module (random-init depth and normal heads) on the same
    backbone as ``cfg``'s forecaster."""
    from df3.lit.build import build_module

    cfg = plain(compose_train(["stage=readout", *TINY, *WINDOWED, f"paths.data_dir={cfg['paths']['data_dir']}",
                               f"paths.output_dir={path.parent / 'readout_run'}"]))
    L.seed_everything(cfg["seed"], verbose=False)
    return save_module(build_module(cfg), path)


def test_df3_predict_renders_the_depth_of_the_frame_and_of_each_forecast(tmp, video, checkpoint_dir):
    """readout_ckpt=<stage=readout checkpoint>: a second row of tiles, the depth the read-out gives the frame's
    tokens and each forecast's, and its cost in the timings."""
    from df3.cli.predict import predict
    from df3.lit.build import load_forecasting, load_readout
    from df3.lit.checkpoint import checkpoint_file
    from df3.viz import DEPTH_CAP_M, depth_rgb

    readout_ckpt = save_readout_checkpoint(tiny_cfg(tmp), tmp / "readout.ckpt")
    out = tmp / "pred_depth"
    report = predict({"input": str(video), "checkpoint_dir": str(checkpoint_dir), "output": str(out), "png": True,
                      "progress": False, "context_step_s": "every_frame", "readout_ckpt": str(readout_ckpt)})
    assert report["error"] is None and all("readout" in f["timings"] for f in report["frames"])
    last = cv2.cvtColor(cv2.imread(str(sorted((out / "frames").glob("*.png"))[-1])), cv2.COLOR_BGR2RGB)
    assert last.shape == (2 * H, 3 * W, 3)  # segmentation row over depth row: now | t+1 | t+3
    module, _ = load_forecasting(checkpoint_file(checkpoint_dir), horizon="short")
    stream = StreamingForecaster.from_module(module, readout=load_readout(readout_ckpt, module))
    results = [stream.push(f) for f in FrameSource(video)]
    r = results[-1]
    assert r.depth.shape == (H, W) and set(r.forecast_depths) == {1, 3}
    assert torch.allclose(r.depth, stream.read_depth([r.features], (H, W))[0])  # the frame's own tokens, read out
    assert not torch.allclose(r.forecast_depths[1], r.depth)  # the forecast's tokens, not the frame's
    tile = depth_rgb(r.depth, DEPTH_CAP_M)[20:]  # below the label band
    assert np.abs(last[H + 20:, :W].astype(int) - tile.astype(int)).mean() < 8  # the rendered tile (PNG of mp4 size)
    with pytest.raises(ValueError, match="runtime=torch"):
        predict({"input": str(video), "checkpoint_dir": str(checkpoint_dir), "output": str(tmp / "x"),
                 "runtime": "onnx", "readout_ckpt": str(readout_ckpt), "progress": False})


def test_predict_reject_stops_at_the_changed_frame_and_keeps_the_log(tmp, checkpoint_dir):
    from df3.cli.predict import predict

    folder = tmp / "sized_frames"
    folder.mkdir()
    frames = moving_shapes(6)
    frames[3] = cv2.resize(frames[3], (96, 48))
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    common = {"input": str(folder), "checkpoint_dir": str(checkpoint_dir), "progress": False, "video": True,
              "context_step_s": "every_frame"}
    with pytest.raises(FrameSizeError, match=r"frame 3 is 48x96 \(HxW\), but the stream's frames are 64x128"):
        predict({**common, "output": str(tmp / "rej"), "on_size_change": "reject"})
    log = json.loads((tmp / "rej" / "stream.json").read_text())
    assert len(log["frames"]) == 3 and "FrameSizeError: frame 3" in log["error"]
    report = predict({**common, "output": str(tmp / "res"), "on_size_change": "resize"})
    assert len(report["frames"]) == 6 and report["error"] is None and report["input_size"] == [H, W]
    assert len(_read_video(tmp / "res" / "prediction.mp4")) == 6
    (tmp / "bad.avi").write_text("not a video")
    with pytest.raises(FrameReadError, match="cv2.VideoCapture could not open"):
        predict({**common, "input": str(tmp / "bad.avi"), "output": str(tmp / "bad")})  # before loading a model

