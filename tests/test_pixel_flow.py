"""model.pixel_flow=dis|dis_fine (df3.fusion.pixel_flow): the warp branch's prior from the pixels of the last two
frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hydra.errors import InstantiationException

from df3.fusion.pixel_flow import clip_pixel_flow, dis_cell_flow
from df3.lit.build import build_module
from df3.utils.cfg import plain
from df3.utils.motion import DIS_ESTIMATORS, motion_cells
from test_pipeline import TINY, compose_train

MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB texture [h, w, 3] uint8 (blurred noise: something an optical flow can follow)."""
    noise = np.random.default_rng(seed).random((h, w, 3)).astype(np.float32)
    return (255 * cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 2.0), None, 0, 1, cv2.NORM_MINMAX)).astype(np.uint8)


def normalised(image: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(image).permute(2, 0, 1).float() / 255
    return (x - torch.tensor(MEAN).view(3, 1, 1)) / torch.tensor(STD).view(3, 1, 1)


@pytest.mark.parametrize("estimator", list(DIS_ESTIMATORS))
@pytest.mark.parametrize("dx, dy", [(4, 0), (-6, 3)])
def test_the_prior_recovers_a_known_shift(dx, dy, estimator):
    """Frame T is frame T-1 moved by (dx, dy) pixels: every interior cell's flow is (dx, dy) / patch, in the
    convention df3.fusion.warp.warp moves a map by, whichever estimator model.pixel_flow names."""
    patch, big = 8, texture(96, 160)
    prev = big[16:80, 16:144]
    cur = big[16 - dy:80 - dy, 16 - dx:144 - dx]  # content at p in T was at p - (dx, dy) in T-1
    flow = dis_cell_flow(normalised(prev)[None], normalised(cur)[None], patch, MEAN, STD, estimator)  # [1, hw, 2]
    assert flow.shape == (1, 8 * 16, 2)
    cells = flow[0].unflatten(0, (8, 16))[1:-1, 1:-1]  # interior cells
    assert torch.allclose(cells.median(0).values.median(0).values, torch.tensor([dx / patch, dy / patch]), atol=0.05)
    assert (cells - torch.tensor([dx / patch, dy / patch])).norm(dim=-1).mean() < 0.15


def test_the_estimators_differ_and_an_unknown_one_is_named():
    gray = [cv2.cvtColor(texture(64, 128, s), cv2.COLOR_RGB2GRAY)[None] for s in (1, 2)]
    coarse, fine = (motion_cells(*gray, 8, name) for name in ("dis", "dis_fine"))
    assert coarse.shape == fine.shape == (1, 8 * 16, 2) and not np.array_equal(coarse, fine)
    with pytest.raises(ValueError, match="'raft'.*dis_fine"):
        motion_cells(*gray, 8, "raft")


def test_clip_prior_reads_the_last_two_frames():
    a, b, c = (normalised(texture(64, 128, s)) for s in (1, 2, 3))
    clip = torch.stack([a, b, c])[None]  # [1, T=3, 3, h, w]
    assert torch.equal(clip_pixel_flow(clip, 8, MEAN, STD), dis_cell_flow(b[None], c[None], 8, MEAN, STD))
    with pytest.raises(ValueError, match="two context frames"):
        clip_pixel_flow(clip[:, :1], 8, MEAN, STD)


@pytest.mark.parametrize("estimator", list(DIS_ESTIMATORS))
def test_an_untrained_forecaster_warps_by_the_prior(tmp_path, estimator):
    """The warp branch adds its own flow (zero at init) to the prior: the forecast with the prior is the forecast
    whose warp moves f_T by it, and the module hands it over, by the estimator the config names, in training and
    evaluation alike."""
    cfg = plain(compose_train(["stage=forecasting", "experiment=demo", *TINY, "fusion=warp_xcorr",
                               f"model.pixel_flow={estimator}", f"paths.data_dir={tmp_path}",
                               f"paths.output_dir={tmp_path}"]))
    module = build_module(cfg)
    f = module.forecaster.eval()
    assert f.pixel_flow == estimator
    frames = torch.stack([normalised(texture(64, 128, s)) for s in range(4)])[None]  # [1, T, 3, 64, 128]
    batch = {"frames": frames, "target_frames": frames[:, -1:]}
    prior = module.pixel_flows(batch)["known_flow"]
    assert torch.equal(prior, clip_pixel_flow(frames, f.backbone.patch_size, f.backbone.mean, f.backbone.std,
                                              estimator))
    assert module.pixel_flows(batch, 3)["known_flows"].shape == (1, 3, *prior.shape[1:])
    with torch.no_grad():
        context = f.backbone.encode_context(frames)
        with_prior, without = f(context, known_flow=prior), f(context)
        assert torch.allclose(module.rollout_batch(batch, context, 1)[:, 0], with_prior, atol=1e-6)
    assert not torch.allclose(with_prior, without, atol=1e-4)


@pytest.mark.parametrize("overrides, match", [(["fusion=xcorr"], "has none"), (["model.pixel_flow=raft"], "raft")])
def test_bad_settings_are_named(tmp_path, overrides, match):
    cfg = plain(compose_train(["stage=forecasting", "experiment=demo", *TINY, "model.pixel_flow=dis", *overrides,
                               f"paths.data_dir={tmp_path}", f"paths.output_dir={tmp_path}"]))
    with pytest.raises(InstantiationException, match=match):  # Hydra's, around the forecaster's ValueError
        build_module(cfg)


def test_the_stream_forecasts_with_the_prior_as_evaluation_does(tmp_path):
    """StreamingForecaster computes the prior from its last two frames, as the training and evaluation loops do from
    a clip's; the exported step takes it as an input, which OnnxStream computes (NumPy and OpenCV) as torch does.
    With dis_fine, not the default estimator: the name must reach the stream, the export and the runner."""
    from df3.deploy.stream import StreamingForecaster

    cfg = plain(compose_train(["stage=forecasting", "experiment=demo", *TINY, "fusion=warp_xcorr",
                               "model.pixel_flow=dis_fine", f"paths.data_dir={tmp_path}",
                               f"paths.output_dir={tmp_path}"]))
    module = build_module(cfg).eval()
    with torch.no_grad():  # the zero-init flow MLP moved off zero, so the prior is added to a learned flow
        module.forecaster.fusion.warp.mlp_flow.fc2.weight.normal_(0, 0.05)
    stream = StreamingForecaster(module.backbone, module.forecaster, _segmenter(cfg, module.backbone), (64, 128),
                                 horizons=(1, 3))
    images = [texture(96, 160, s)[16:80, 16:144] for s in range(3)] + [texture(96, 160, 3)[12:76, 20:148]]
    results = [stream.push(im) for im in images]
    assert results[-1].ready
    frames = torch.stack([stream.preprocess(im)[0] for im in images])[None]  # [1, T, 3, 64, 128]
    batch = {"frames": frames, "target_frames": torch.zeros(1, 3, *frames.shape[2:])}
    with torch.no_grad():
        expected = module.rollout_batch(batch, module.backbone.encode_context(frames), 1)  # [1, 3, N, C]
        without = module.forecaster.rollout(module.backbone.encode_context(frames), 3)
    assert torch.allclose(results[-1].forecasts[1], expected[:, 0], atol=1e-5)
    assert torch.allclose(results[-1].forecasts[3], expected[:, 2], atol=1e-5)
    assert not torch.allclose(results[-1].forecasts[3], without[:, 2], atol=1e-4)

    # the exported step takes the prior as an input; the runner computes it from its own last two frames
    from df3.deploy.export import LOGITS_RTOL, export_step, torch_logits
    from df3.deploy.onnx_runner import OnnxStream

    meta = export_step(stream, tmp_path / "prior.onnx")
    assert meta["pixel_flow"] == "dis_fine" and "prior" in meta["inputs"]
    runner = OnnxStream(tmp_path / "prior.onnx", threads=1)
    stream.reset()
    for image in [*images, texture(96, 160, 4)[18:82, 14:142]]:
        a, b = stream.push(image), runner.push(image)
        ref = torch_logits(stream, a).numpy()
        got = np.stack([b.logits, *b.forecast_logits.values()])
        assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < LOGITS_RTOL
    assert b.ready and set(b.forecasts) == {1, 3}


def _segmenter(cfg: dict, backbone):
    from hydra.utils import instantiate

    return instantiate(cfg["segmenter"], backbone=backbone, image_size=(64, 128), _convert_="all").eval()
