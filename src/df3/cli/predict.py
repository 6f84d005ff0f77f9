"""df3-predict input=<video|frame folder> checkpoint_dir=<dir> output=<dir>: stream a video through DF³.

The stream's context frames are ``context_step_s`` seconds apart: of the input, the frames whose timestamps are
nearest t0 + k * step (df3.data.video.nearest_frames) are pushed, the others skipped. The default is the checkpoint's
own spacing (``run_context_step_s``); ``context_step_s=every_frame`` pushes every input frame. Only pushed frames are
written: ``prediction.mp4`` (current segmentation | forecast t+1 | forecast t+3, as overlays on the current frame),
optionally one PNG per frame, and ``stream.json`` (per-frame readiness and latency, with a median/p90 summary).

An action-conditioned checkpoint (``model=df3_actions``) needs ``actions=<folder of *_vehicle.json | CSV>``: one
odometry row per input frame (speed m/s, yawRate rad/s); the forecast step after a pushed frame takes that frame's
row times ``action_dt`` (seconds of one step; default the context step), the steps after it the rows of the next
pushed frames, and past the last the last row holds (df3.data.vehicle.stream_actions).

``runtime=onnx`` streams through the exported step on onnxruntime (df3.deploy.onnx_runner.OnnxStream): the file
``onnx=``, else ``forecaster.onnx`` beside the checkpoint (df3-export's default) when it is newer than the checkpoint,
else one exported now into the output folder. ``labels=true`` writes every class map as a trainId PNG.
"""

from __future__ import annotations

import json
import logging
import math
from fractions import Fraction
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

from df3.actions.forecaster import is_conditioned
from df3.config import conf_dir
from df3.data.vehicle import OdometryError, read_odometry, stream_actions
from df3.data.video import CITYSCAPES_FPS, nearest_frames, run_context_step_s
from df3.deploy.export import default_artifact, export_checkpoint
from df3.deploy.frames import FrameSource
from df3.deploy.onnx_runner import OnnxStream
from df3.deploy.stream import StreamingForecaster, latency_summary
from df3.lit.build import load_forecasting, load_readout
from df3.lit.checkpoint import checkpoint_file, load_run
from df3.utils.cfg import plain
from df3.viz import stream_frame

log = logging.getLogger("df3.predict")
VIDEO_FORMATS = (("prediction.mp4", "mp4v"), ("prediction.avi", "MJPG"))  # tried in order
RUNTIMES = ("torch", "onnx")
EVERY_FRAME = "every_frame"  # context_step_s=every_frame: every input frame is a context step
FRAME_INTERVAL_SLACK = 0.01  # a step up to 1 % shorter than the frame interval still finds distinct frames


def open_video_writer(out_dir: Path, size_wh: tuple[int, int], fps: float):
    """A cv2.VideoWriter for ``VIDEO_FORMATS``' first container/codec that opens here, and its path."""
    import cv2

    tried = []
    for name, codec in VIDEO_FORMATS:
        writer = cv2.VideoWriter(str(out_dir / name), cv2.VideoWriter_fourcc(*codec), float(fps), size_wh)
        if writer.isOpened():
            return writer, out_dir / name
        writer.release()
        tried.append(f"{name} ({codec})")
    raise OSError(f"cv2.VideoWriter could not open any of {tried} in {out_dir}; use video=false png=true")


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("df3-predict"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("{task.fields[status]}"), disable=not enabled, transient=False)


def predict(cfg: DictConfig | dict) -> dict:
    """Run the stream over ``cfg.input``; return what stream.json holds."""
    import cv2

    cfg = plain(cfg)
    checkpoint = cfg.get("checkpoint") or cfg.get("checkpoint_dir")
    if not checkpoint:
        raise ValueError("df3-predict: give checkpoint_dir=<dir with forecaster.ckpt> or checkpoint=<.ckpt>")
    step = context_step(cfg.get("context_step_s"))  # a bad input fails before the model loads
    source = open_source(cfg)
    times = source.times()
    if isinstance(step, float):
        check_step(step, times, source)
    odometry = read_odometry(cfg["actions"]) if cfg.get("actions") else None
    out = Path(cfg["output"]).expanduser()
    stream, run_cfg = open_stream(cfg, checkpoint, out)
    if step is None:  # the checkpoint's own spacing
        run_cfg = run_cfg or load_run(checkpoint_file(checkpoint), "checkpoint")[0]
        step = run_context_step_s(run_cfg["data"])
        check_step(step, times, source, "the checkpoint's")
    pushed = step_indices(times, None if step == EVERY_FRAME else step, cfg.get("max_frames"))
    action_dt = _action_dt(cfg, source, odometry, pushed, step)
    conditioned = stream.action_conditioned if isinstance(stream, OnnxStream) else is_conditioned(stream.forecaster)
    if conditioned and odometry is None:
        raise ValueError(f"df3-predict: {checkpoint} is action-conditioned (model=df3_actions); "
                         "give actions=<folder of *_vehicle.json files | CSV with columns speed, yawRate>")
    if odometry is not None and not conditioned:
        raise ValueError(f"df3-predict: actions={cfg['actions']!r} given, but {checkpoint} is observation-only "
                         "(model=df3); drop actions=")
    out.mkdir(parents=True, exist_ok=True)
    for key, folder in (("png", "frames"), ("labels", "labels")):
        if cfg.get(key):
            (out / folder).mkdir(exist_ok=True)
    interval = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    input_fps = float(source.fps or (1.0 / interval if interval > 0 else 0.0))
    fps = float(cfg.get("fps") or ((input_fps or 10.0) if step == EVERY_FRAME else 1.0 / step))
    report = {"input": str(source.path), "checkpoint": str(checkpoint), "runtime": cfg.get("runtime", "torch"),
              "output": str(out), "fps": fps, "context_step_s": step, "input_fps": input_fps,
              "input_frames": len(times),
              "stream": stream.describe(), "video": None, "input_size": None, "error": None,
              "actions": cfg.get("actions"), "action_dt": action_dt}
    records: list[dict] = []
    writer = None
    try:
        with _progress(cfg.get("progress", True)) as bar:
            task = bar.add_task("frames", total=len(pushed), status="")
            rows = None if odometry is None else odometry[np.minimum(pushed, len(odometry) - 1)]  # one per step
            for i, (index, image) in enumerate(source.read(pushed)):
                action = None if rows is None else stream_actions(rows, i, stream.horizons[-1], action_dt)
                result = stream.push(image, action)
                canvas = cv2.cvtColor(stream_frame(image, result, cfg.get("alpha", 0.5), cfg.get("tile_width"),
                                                   stream.horizons), cv2.COLOR_RGB2BGR)
                if cfg.get("video", True):
                    if writer is None:
                        writer, video_path = open_video_writer(out, (canvas.shape[1], canvas.shape[0]), fps)
                        report["video"] = video_path.name
                    writer.write(canvas)
                if cfg.get("png"):
                    cv2.imwrite(str(out / "frames" / f"{result.frame_index:06d}.png"), canvas)
                if cfg.get("labels"):
                    write_labels(out / "labels", result)
                report["input_size"] = list(result.input_size)
                records.append({"index": result.frame_index, "source_index": index,
                                "time_s": round(float(times[index]), 6), "ready": result.ready,
                                "message": result.message,
                                "timings": {k: round(v, 3) for k, v in result.timings.items()}})
                bar.update(task, advance=1, status=f"{result.timings['total']:.0f} ms  {result.message}")
    except Exception as err:
        report["error"] = f"{type(err).__name__}: {err}"
        raise
    finally:
        if writer is not None:
            writer.release()
        report["summary"] = latency_summary(records)
        report["frames"] = records
        (out / "stream.json").write_text(json.dumps(report, indent=2))
    s = report["summary"]
    log.info("%d of %d input frames pushed (%d warming up); total per frame over %s: median %.1f ms, p90 %.1f ms; "
             "wrote %s",
             s["frames"], len(times), s["warmup_frames"], s["over"], s.get("total_ms_median", float("nan")),
             s.get("total_ms_p90", float("nan")), out)
    return report


def open_stream(cfg: dict, checkpoint, out: Path) -> tuple[StreamingForecaster | OnnxStream, dict | None]:
    """The stream ``cfg.runtime`` names, torch's ``StreamingForecaster`` or the exported step on onnxruntime, and the
    checkpoint's run config where it was read (torch; None for onnx)."""
    runtime = cfg.get("runtime", "torch")
    horizons, on_size_change = cfg.get("horizons", (1, 3)), cfg.get("on_size_change", "resize")
    if runtime == "torch":
        module, run_cfg = load_forecasting(checkpoint_file(checkpoint), horizon="short")
        extra = {"readout": load_readout(cfg["readout_ckpt"], module)} if cfg.get("readout_ckpt") else {}
        return StreamingForecaster.from_module(module, horizons=horizons, device=cfg.get("device", "cpu"),
                                               dtype=cfg.get("dtype"), on_size_change=on_size_change,
                                               **extra), run_cfg
    if runtime != "onnx":
        raise ValueError(f"runtime={runtime!r}; expected one of {RUNTIMES}")
    if cfg.get("readout_ckpt"):
        raise ValueError("readout_ckpt= renders depth with runtime=torch; the ONNX export holds the segmentation "
                         "read-out only")
    if str(cfg.get("dtype") or "float32") != "float32":
        raise ValueError(f"runtime=onnx runs the float32 export; dtype={cfg['dtype']!r} is for runtime=torch")
    path = onnx_artifact(cfg, checkpoint, out)
    device = str(cfg.get("device", "cpu"))
    providers = (["CPUExecutionProvider"] if device == "cpu" else None if device == "auto"
                 else ["CUDAExecutionProvider", "CPUExecutionProvider"])
    stream = OnnxStream(path, providers=providers, on_size_change=on_size_change)
    if sorted({int(h) for h in horizons}) != list(stream.horizons):
        raise ValueError(f"onnx={str(path)!r} forecasts horizons {list(stream.horizons)}, but horizons="
                         f"{list(horizons)}: export it again with df3-export horizons={list(horizons)}")
    return stream, None


def onnx_artifact(cfg: dict, checkpoint, out: Path) -> Path:
    """``cfg.onnx``; else df3-export's file beside the checkpoint if it is newer; else one exported now to ``out``."""
    if cfg.get("onnx"):
        path = Path(cfg["onnx"]).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"onnx={str(path)!r} does not exist (write it with df3-export checkpoint=...)")
        return path
    beside = default_artifact(checkpoint)
    ckpt = Path(checkpoint).expanduser()
    ckpt = ckpt / "forecaster.ckpt" if ckpt.is_dir() else ckpt
    if beside.is_file() and ckpt.is_file() and beside.stat().st_mtime >= ckpt.stat().st_mtime:
        return beside
    out.mkdir(parents=True, exist_ok=True)
    log.info("exporting %s to %s for runtime=onnx", checkpoint, out / "forecaster.onnx")
    return Path(export_checkpoint(checkpoint, out / "forecaster.onnx", horizons=cfg.get("horizons", (1, 3)),
                                  verify_frames=0)["path"])


def write_labels(folder: Path, result) -> None:
    """The frame's class maps as trainId PNGs: ``<index>_t.png`` and, once ready, ``<index>_t+<h>.png``."""
    import cv2

    maps = {"t": result.segmentation, **{f"t+{h}": m for h, m in result.forecast_segmentations.items()}}
    for name, m in maps.items():
        m = m.numpy() if hasattr(m, "numpy") else m
        cv2.imwrite(str(folder / f"{result.frame_index:06d}_{name}.png"), m.astype("uint8"))


def context_step(value) -> float | str | None:
    """``context_step_s`` checked: seconds (a number, or a fraction such as ``2/17``), ``every_frame``, or None
    (the checkpoint's own spacing)."""
    if value is None or value == EVERY_FRAME:
        return value
    try:
        if isinstance(value, bool):
            raise TypeError
        step = float(Fraction(value.strip()) if isinstance(value, str) else value)
    except (TypeError, ValueError, ZeroDivisionError):
        step = None
    if step is None or not math.isfinite(step) or step <= 0:
        raise ValueError(f"context_step_s={value!r}: expected a positive number of seconds (e.g. 0.1 or 3/17), "
                         f"{EVERY_FRAME} (every input frame is a step) or null (the checkpoint's own spacing)")
    return step


def open_source(cfg: dict) -> FrameSource:
    """The input, with a frame folder's ``input_fps`` (null: 17); a video's frame times are its own timestamps."""
    source = FrameSource(cfg["input"])
    fps = cfg.get("input_fps")
    if fps is not None and not source.is_folder:
        raise ValueError(f"input_fps={fps!r} is for a folder of frames, but input={str(source.path)!r} is a video: "
                         "its frames' own timestamps are used; drop input_fps=")
    if fps is None:
        fps = CITYSCAPES_FPS
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"input_fps={fps!r}: expected the frame folder's frame rate, a positive number")
    if source.is_folder:
        source.fps = float(fps)
    return source


def check_step(step: float | str, times: np.ndarray, source: FrameSource, whose: str = "") -> None:
    """Refuse a step shorter than the input's frame interval (median): its steps would repeat frames."""
    if step == EVERY_FRAME or len(times) < 2:
        return
    interval = float(np.median(np.diff(times)))
    if step < interval * (1 - FRAME_INTERVAL_SLACK):
        raise ValueError(f"context_step_s={step:.4f} s ({whose + ' ' if whose else ''}context step) is shorter than "
                         f"input={str(source.path)!r}'s frame interval, {interval:.4f} s ({1 / interval:.2f} fps): its "
                         f"steps would repeat frames; expected a step of at least {interval:.4f} s, or "
                         f"context_step_s={EVERY_FRAME}")


def step_indices(times: np.ndarray, step: float | None, max_frames: int | None = None) -> np.ndarray:
    """The source frames pushed: those nearest t0 + k * step (k = 0, 1, ... up to the last frame's time), each
    once; every frame when ``step`` is None; the first ``max_frames`` of them. times: [F] -> [N] int64."""
    if step is None:
        pushed = np.arange(len(times), dtype=np.int64)
    else:
        steps = int(math.floor((times[-1] - times[0]) / step + 1e-9)) + 1
        pushed = np.unique(nearest_frames(times, times[0] + step * np.arange(steps)))
    return pushed if max_frames is None else pushed[: int(max_frames)]


def _action_dt(cfg: dict, source: FrameSource, odometry, pushed: np.ndarray, step) -> float | None:
    """Seconds of one forecast step (``action_dt``, default the context step) with the odometry's checks."""
    if odometry is None:
        return None
    needed = int(pushed[-1]) + 1
    if len(odometry) < needed:
        raise OdometryError(f"actions={cfg['actions']!r} holds {len(odometry)} row(s), but input={str(source.path)!r} "
                            f"has {needed} frame(s) up to its last pushed one: expected one odometry row per frame")
    dt = cfg.get("action_dt")
    if dt is None:
        dt = 1.0 / source.fps if step == EVERY_FRAME else step
    return float(dt)


@hydra.main(config_path=conf_dir(), config_name="predict", version_base="1.3")
def main(cfg: DictConfig) -> None:
    predict(cfg)


if __name__ == "__main__":
    main()
