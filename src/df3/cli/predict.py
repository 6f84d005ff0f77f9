"""df3-predict input=<video|frame folder> checkpoint_dir=<dir> output=<dir>: stream a video through DF³.

Writes ``prediction.mp4`` (current segmentation | forecast t+1 | forecast t+3, as overlays on the current frame),
optionally one PNG per frame, and ``stream.json`` (per-frame readiness and latency, with a median/p90 summary).

An action-conditioned checkpoint (``model=df3_actions``) needs ``actions=<folder of *_vehicle.json | CSV>``: one
odometry row per input frame (speed m/s, yawRate rad/s); the forecast step after frame i takes row i times
``action_dt`` (seconds between two input frames; default 1 / fps), rows past the end hold the last one
(df3.data.vehicle.stream_actions).

``runtime=onnx`` streams through the exported step on onnxruntime (df3.deploy.onnx_runner.OnnxStream): the file
``onnx=``, else ``forecaster.onnx`` beside the checkpoint (df3-export's default) when it is newer than the checkpoint,
else one exported now into the output folder. ``labels=true`` writes every class map as a trainId PNG.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from omegaconf import DictConfig

from df3.actions.forecaster import is_conditioned
from df3.config import conf_dir
from df3.data.vehicle import OdometryError, read_odometry, stream_actions
from df3.deploy.export import default_artifact, export_checkpoint
from df3.deploy.frames import FrameSource
from df3.deploy.onnx_runner import OnnxStream
from df3.deploy.stream import StreamingForecaster, latency_summary
from df3.utils.cfg import plain
from df3.viz import stream_frame

log = logging.getLogger("df3.predict")
VIDEO_FORMATS = (("prediction.mp4", "mp4v"), ("prediction.avi", "MJPG"))  # tried in order
RUNTIMES = ("torch", "onnx")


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
    source = FrameSource(cfg["input"], cfg.get("max_frames"))  # a bad input fails before the model loads
    odometry, action_dt = _odometry(cfg, source)
    out = Path(cfg["output"]).expanduser()
    stream = open_stream(cfg, checkpoint, out)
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
    fps = float(cfg.get("fps") or source.fps or 10.0)
    report = {"input": str(source.path), "checkpoint": str(checkpoint), "runtime": cfg.get("runtime", "torch"),
              "output": str(out), "fps": fps,
              "stream": stream.describe(), "video": None, "input_size": None, "error": None,
              "actions": cfg.get("actions"), "action_dt": action_dt}
    records: list[dict] = []
    writer = None
    try:
        with _progress(cfg.get("progress", True)) as bar:
            task = bar.add_task("frames", total=source.count, status="")
            for i, image in enumerate(source):
                action = None if odometry is None else stream_actions(odometry, i, stream.horizons[-1], action_dt)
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
                records.append({"index": result.frame_index, "ready": result.ready, "message": result.message,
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
    log.info("%d frames (%d warming up); total per frame over %s: median %.1f ms, p90 %.1f ms; wrote %s",
             s["frames"], s["warmup_frames"], s["over"], s.get("total_ms_median", float("nan")),
             s.get("total_ms_p90", float("nan")), out)
    return report


def open_stream(cfg: dict, checkpoint, out: Path) -> StreamingForecaster | OnnxStream:
    """The stream ``cfg.runtime`` names: torch's ``StreamingForecaster`` or the exported step on onnxruntime."""
    runtime = cfg.get("runtime", "torch")
    horizons, on_size_change = cfg.get("horizons", (1, 3)), cfg.get("on_size_change", "resize")
    if runtime == "torch":
        return StreamingForecaster.from_checkpoint(checkpoint, horizons=horizons, device=cfg.get("device", "cpu"),
                                                   dtype=cfg.get("dtype"), on_size_change=on_size_change)
    if runtime != "onnx":
        raise ValueError(f"runtime={runtime!r}; expected one of {RUNTIMES}")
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
    return stream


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


def _odometry(cfg: dict, source) -> tuple[object, float | None]:
    """(odometry [F, 2] of ``cfg.actions`` or None, seconds per input frame) with their checks."""
    if not cfg.get("actions"):
        return None, None
    odometry = read_odometry(cfg["actions"])
    if source.count is not None and len(odometry) < source.count:
        raise OdometryError(f"actions={cfg['actions']!r} holds {len(odometry)} row(s), but input={str(source.path)!r} "
                            f"has {source.count} frame(s): expected one odometry row per frame")
    dt = cfg.get("action_dt")
    if dt is None:
        fps = cfg.get("fps") or source.fps
        if not fps:
            raise ValueError(f"df3-predict: input={str(source.path)!r} has no frame rate; give action_dt=<seconds "
                             "between two input frames> (or fps=) to turn speed and yawRate into actions")
        dt = 1.0 / float(fps)
    return odometry, float(dt)


@hydra.main(config_path=conf_dir(), config_name="predict", version_base="1.3")
def main(cfg: DictConfig) -> None:
    predict(cfg)


if __name__ == "__main__":
    main()
