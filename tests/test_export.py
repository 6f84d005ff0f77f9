"""df3-export: the streaming step as ONNX, run by onnxruntime without torch, against the torch stream.

One tiny model in the demo's configuration (fusion=warp_xcorr with model.pixel_flow=dis_fine, context_attention=frame,
rollout_warp=anchor; horizons 1 and 3) on three overlapping windows, with a backbone whose blocks mix tokens and
trained parts perturbed away from their initial values (zero-init gates and shortcuts would hide a wrong graph), is
exported once by the console script and shared.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from safetensors.torch import save_file

from conftest import mixing
from df3.config import CONF_DIR
from df3.deploy.export import (
    LABELS_EQUAL,
    LOGITS_RTOL,
    ExportError,
    StreamStep,
    export_checkpoint,
    export_step,
    torch_logits,
    verify,
)
from df3.deploy.onnx_runner import FrameSizeError, OnnxStream, resize_labels
from df3.deploy.stream import StreamingForecaster
from df3.lit.build import build_module
from df3.utils.cfg import plain
from test_pipeline import TINY, compose_train, save_module
from test_stream import moving_shapes, write_video

BIN = Path(sys.executable).parent
DEMO = ["stage=forecasting", "experiment=demo", *TINY, "window.size=[64,64]", "window.stride=[64,32]"]
NUM_FRAMES = 8  # T = 4: the ring of T slots wraps after frame 4


def demo_cfg(tmp: Path, *extra: str) -> dict:
    return plain(compose_train([*DEMO, f"paths.data_dir={tmp / 'data'}", f"paths.output_dir={tmp / 'run'}", *extra]))


def perturb(*modules: torch.nn.Module, seed: int = 1, scale: float = 0.05) -> None:
    """Every trainable parameter moved off its init, by ``scale`` of its mean size (zeros by ``scale`` x 0.1)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in modules:
            for p in module.parameters():
                if p.requires_grad:
                    p.add_(scale * (p.abs().mean() + 0.1) * torch.randn(p.shape, generator=g))


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def checkpoint_dir(tmp) -> Path:
    """A forecasting checkpoint whose stored backbone file is a mixing tiny ViT, its trained parts perturbed."""
    torch.manual_seed(0)
    vit = mixing(instantiate(demo_cfg(tmp, "backbone.checkpoint=null")["backbone"])).vit
    save_file({k: v.contiguous() for k, v in vit.state_dict().items()}, str(tmp / "vit.safetensors"))
    cfg = demo_cfg(tmp, f"backbone.checkpoint={tmp / 'vit.safetensors'}")
    cfg = {**cfg, "stage": {**cfg["stage"], "segmenter_cfg": cfg["segmenter"]}}
    L.seed_everything(0, verbose=False)
    module = build_module(cfg)
    perturb(module.forecaster, module.segmenter)
    save_module(module, tmp / "ck" / "forecaster.ckpt")
    return tmp / "ck"


@pytest.fixture(scope="module")
def exported(tmp, checkpoint_dir) -> Path:
    """df3-export on the checkpoint (conf/export.yaml composed as the console script composes it; verify=false: the
    tests below compare the file with torch)."""
    from df3.cli.export import run

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("export", overrides=[f"checkpoint_dir={checkpoint_dir}", "format=onnx", "verify=false",
                                           f"paths.output_dir={tmp / 'export_run'}"])
    meta = run(cfg)
    assert meta["path"] == str(checkpoint_dir / "forecaster.onnx") and meta["exporter"] == "torchscript"
    assert (BIN / "df3-export").is_file()  # the console script that calls run
    return checkpoint_dir / "forecaster.onnx"


def test_the_exported_step_streams_like_torch(checkpoint_dir, exported):
    """Frames of another size than the training one (the runner resizes them as the loader does, and the class maps
    back), over a stream long enough that every slot of the state's ring is refilled (8 frames, T = 4)."""
    stream = StreamingForecaster.from_checkpoint(checkpoint_dir)
    runner = OnnxStream(exported, threads=1)
    T = runner.num_context
    assert (T, runner.horizons, runner.meta["context_attention"], runner.meta["rollout_warp"]) == (4, (1, 3), "frame",
                                                                                                   "anchor")
    assert runner.state_shapes == {"tokens": (4, 3, 21, 64), "kv": (4, 1, 2, 3, 2, 21, 32), "count": ()}
    for i, frame in enumerate(moving_shapes(NUM_FRAMES, size=(96, 192))):
        a, b = stream.push(frame), runner.push(frame)
        assert (b.frame_index, b.ready, b.message, b.input_size) == (a.frame_index, a.ready, a.message, a.input_size)
        assert b.ready == (i >= T - 1) and set(b.forecasts) == set(a.forecasts)
        ref = torch_logits(stream, a).numpy()  # [1 + len(forecasts), K, 64, 128]
        assert rel(np.stack([b.logits, *b.forecast_logits.values()]), ref) < LOGITS_RTOL
        assert rel(np.stack([b.features, *b.forecasts.values()]),
                   torch.stack([a.features, *a.forecasts.values()]).numpy()) < LOGITS_RTOL
        maps = [(a.segmentation, b.segmentation), *((a.forecast_segmentations[h], b.forecast_segmentations[h])
                                                    for h in a.forecasts)]
        for x, y in maps:
            assert y.shape == (96, 192) and np.mean(x.numpy() == y) >= LABELS_EQUAL
    # the state the runner holds is the torch stream's: the last T frames' tokens and keys/values, oldest first
    assert int(runner.state["count"]) == T
    assert rel(runner.state["tokens"], torch.stack(stream.state.frames).numpy()) < LOGITS_RTOL
    kv = torch.stack([torch.stack([torch.stack([b.k, b.v]) for b in f]) for f in stream.state.kv]).numpy()
    assert rel(runner.state["kv"], kv) < LOGITS_RTOL
    assert a.ready and not np.allclose(b.forecast_logits[3], b.forecast_logits[1], atol=1e-3)  # t+3 is not t+1

    runner.reset()
    assert not runner.push(moving_shapes(1)[0]).ready and runner.frame_index == 1
    with pytest.raises(ValueError, match=r"numpy \[H, W, 3\] uint8 RGB array, got shape \(64, 128\)"):
        runner.push(moving_shapes(1)[0][..., 0])
    with pytest.raises(ValueError, match="takes no actions"):
        runner.push(moving_shapes(1)[0], action=[1.0, 0.0])
    strict = OnnxStream(exported, on_size_change="reject")
    strict.push(moving_shapes(1)[0])
    with pytest.raises(FrameSizeError, match=r"frame 1 is 96x192 \(HxW\), but the stream's frames are 64x128"):
        strict.push(moving_shapes(1, size=(96, 192))[0])


def test_label_resize_is_cv2_nearest():
    labels = np.random.default_rng(0).integers(0, 19, (3, 13, 29), dtype=np.uint8)
    for size in [(13, 29), (40, 7), (64, 128), (5, 30)]:
        ours = resize_labels(labels, size)
        assert all(np.array_equal(o, cv2.resize(m, size[::-1], interpolation=cv2.INTER_NEAREST))
                   for o, m in zip(ours, labels))


def test_df3_predict_runtime_onnx_writes_the_torch_label_maps(tmp, checkpoint_dir, exported):
    """runtime=onnx with no onnx= finds df3-export's file beside the checkpoint."""
    from df3.cli.predict import predict

    video = write_video(tmp / "shapes.mp4", moving_shapes(7))
    common = {"input": str(video), "checkpoint_dir": str(checkpoint_dir), "progress": False, "video": False,
              "labels": True, "context_step_s": "every_frame"}
    torch_run = predict({**common, "output": str(tmp / "pred_torch"), "runtime": "torch"})
    onnx_run = predict({**common, "output": str(tmp / "pred_onnx"), "runtime": "onnx"})
    assert onnx_run["stream"]["runtime"] == "onnx" and onnx_run["stream"]["onnx"] == str(exported)
    assert [f["ready"] for f in onnx_run["frames"]] == [f["ready"] for f in torch_run["frames"]]
    assert onnx_run["summary"]["ready_frames"] == 4 and "step_ms_median" in onnx_run["summary"]
    names = sorted(p.name for p in (tmp / "pred_torch" / "labels").iterdir())
    assert len(names) == 3 + 3 * 4 and "000006_t+3.png" in names  # 7 frames now, 4 ready ones at t+1 and t+3
    assert names == sorted(p.name for p in (tmp / "pred_onnx" / "labels").iterdir())
    for name in names:
        a, b = (cv2.imread(str(tmp / run / "labels" / name), cv2.IMREAD_UNCHANGED) for run in ("pred_torch",
                                                                                                "pred_onnx"))
        assert a.shape == (64, 128) and np.mean(a == b) >= LABELS_EQUAL, name
    with pytest.raises(ValueError, match="runtime='tflite'; expected one of"):
        predict({**common, "output": str(tmp / "bad"), "runtime": "tflite"})
    with pytest.raises(ValueError, match="forecasts horizons \\[1, 3\\], but horizons=\\[1, 2\\]"):
        predict({**common, "output": str(tmp / "bad"), "runtime": "onnx", "horizons": [1, 2]})


def test_an_action_conditioned_forecaster_exports_with_the_action_as_an_input(tmp):
    torch.manual_seed(0)
    # radii 1, 2: a shorter trace; the ego flow enters the warp branch, which the radii do not change
    cfg = demo_cfg(tmp, "model=df3_actions", "model.pixel_flow=null", "data.actions=true", "backbone.checkpoint=null",
                   "fusion.radii=[1,2]")
    stream = StreamingForecaster.from_config(cfg)
    mixing(stream.backbone)
    perturb(stream.forecaster, stream.segmenter, scale=0.2)  # the ego-flow field starts at zero
    meta = export_step(stream, tmp / "actions.onnx")
    assert meta["action_conditioned"] and meta["inputs"][-1] == "action" and meta["action_shape"] == [3, 2]
    frames = moving_shapes(5)  # T + 1: the ring wraps
    report = verify(stream, tmp / "actions.onnx", frames, action=[[1.5, 0.02], [1.0, -0.05], [0.5, 0.0]])
    assert report["logits_rel_max"] < LOGITS_RTOL and report["labels_equal_min"] >= LABELS_EQUAL
    runner = OnnxStream(tmp / "actions.onnx")
    with pytest.raises(ValueError, match="this export is action-conditioned"):
        runner.push(frames[0])
    with pytest.raises(ValueError, match=r"expected \[3, 2\] \(one action per forecast step up to t\+3\)"):
        runner.push(frames[0], action=np.zeros((2, 2)))


def test_what_does_not_export_is_named(tmp, monkeypatch):
    torch.manual_seed(0)
    stream = StreamingForecaster.from_config(demo_cfg(tmp, "backbone.checkpoint=null"), horizons=(1,))  # a short trace
    fusion = stream.forecaster.fusion
    xcorr = fusion.xcorr.forward
    # an op ONNX has no translation for, inside the fusion's correlation branch
    monkeypatch.setattr(fusion.xcorr, "forward", lambda last, prev: (xcorr(last, prev)[0] + torch.linalg.svd(
        last)[1].sum(), xcorr(last, prev)[1]))
    with pytest.raises(ExportError, match=r"the fusion \(fusion=warp_xcorr: df3.fusion.warp_xcorr.WarpXcorrFusion\) "
                                          r"does not export to ONNX \(opset 20\).*svd"):
        export_step(stream, tmp / "bad.onnx")
    assert not (tmp / "bad.onnx").exists()
    with pytest.raises(ExportError, match="dtype=torch.bfloat16: the ONNX step is exported in float32"):
        export_step(StreamingForecaster(stream.backbone, stream.forecaster, stream.segmenter, stream.image_size,
                                        stream.window, stream.stride, dtype="bfloat16"), tmp / "bf16.onnx")
    with pytest.raises(ValueError, match="exporter='jit'; expected one of \\('torchscript', 'dynamo'\\)"):
        export_checkpoint(tmp / "missing", exporter="jit")
    with pytest.raises(ExportError, match="ForesightForecaster\\) is not df3's DF3Forecaster"):
        StreamStep(type("S", (), {"forecaster": type("ForesightForecaster", (), {})()})())
    with pytest.raises(ValueError, match="format='tflite'; df3-export writes \\('onnx',\\)"):
        export_checkpoint(tmp / "missing", fmt="tflite")
    with pytest.raises(FileNotFoundError, match="does not exist \\(write it with df3-export\\)"):
        OnnxStream(tmp / "missing.onnx")


@pytest.mark.slow
def test_the_dynamo_exporter_writes_the_same_step(tmp, checkpoint_dir):
    """exporter=dynamo (torch.export, then onnxscript's translation): the same numbers, a minute to export here."""
    meta = export_checkpoint(checkpoint_dir, tmp / "dynamo.onnx", exporter="dynamo")
    assert meta["verify"]["logits_rel_max"] < LOGITS_RTOL and meta["verify"]["labels_equal_min"] >= LABELS_EQUAL


def test_runtimes_time_one_step_and_its_floor(tmp, checkpoint_dir):
    """python -m df3.cli.timing runtimes' measure: torch eager, torch.compile and onnxruntime run the same step
    (their class scores agree), the floor is the step's own read-out of the current frame, and the FLOPs and the
    overhead ratio are the ones the table states."""
    from df3.bench.runtimes import RUNTIMES, FloorStep, count_flops, markdown, measure_runtimes

    stream = StreamingForecaster.from_checkpoint(checkpoint_dir)
    step = StreamStep(stream).eval()
    frame = torch.from_numpy(moving_shapes(1, size=(64, 128))[0])
    state = step.empty_state()
    with torch.no_grad():  # the inputs after the state: the pixel-flow prior of the demo's configuration
        labels, logits, *_ = step(frame, *state.values(), *step.example_inputs()[1 + len(state):])
        floor_labels, floor_logits = FloorStep(step)(frame)
    assert torch.equal(floor_labels[0], labels[0]) and torch.allclose(floor_logits[0], logits[0], atol=1e-6)

    result = measure_runtimes(stream, frames=2, warmup=4, threads=1, workdir=tmp / "runtimes")
    rows = result["runtimes"]
    assert list(rows) == list(RUNTIMES) and result["frames_timed"] == 2
    floor = count_flops(FloorStep(step).eval(), (frame,))
    assert rows["onnx"]["floor_gflops"] == pytest.approx(floor / 1e9)
    # t+1 and t+3 (3 forecast steps) and 3 read-outs cost more than one encode and one read-out
    assert result["flops_ratio"] == pytest.approx(rows["eager"]["step_gflops"] / rows["eager"]["floor_gflops"])
    assert result["flops_ratio"] > 2
    for name, r in rows.items():
        assert r["logits_rel_to_first"] < LOGITS_RTOL, name  # every runtime computes eager's numbers
        assert r["overhead"] == pytest.approx(r["step_ms_median"] / (r["floor_ms_median"] * result["flops_ratio"]),
                                              rel=1e-3)
        assert f"| {name} |" in markdown(result)
    assert result["fastest"] in RUNTIMES and result["goal_met"] == (rows[result["fastest"]]["overhead"] <= 1.2)
    assert result["pixel_prior"]["ms_median"] > 0 and "pixel-flow prior" in markdown(result)  # timed beside the step
