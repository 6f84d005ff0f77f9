"""Figures: pixel sizes, that the palette and the PCA colours land where they should, curves from real CSV logs,
and the demo's and the planner's figures from a checkpoint and its data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger

from df3.data.cityscapes import CLASS_NAMES, PALETTE
from df3.data.datamodule import DF3DataModule
from df3.viz import (
    PANEL_PX,
    TITLE_PX,
    candidate_actions_figure,
    colorize,
    feature_pca,
    fig4,
    find_metrics_csvs,
    metric_family,
    pca_rgb,
    training_curves,
)
from test_stream import save_forecasting_checkpoint, tiny_cfg

CAR, ROAD = CLASS_NAMES.index("car"), CLASS_NAMES.index("road")


def bgr(rgb) -> list[int]:
    return list(rgb)[::-1]


def test_colorize_uses_the_cityscapes_palette_and_blacks_out_ignore():
    rgb = colorize(torch.tensor([[0, CAR, 255]]))
    assert rgb[0, 0].tolist() == list(PALETTE[0]) and rgb[0, 1].tolist() == list(PALETTE[CAR])
    assert rgb[0, 2].tolist() == [0, 0, 0]


def test_fig4_layout_size_and_colours(tmp_path):
    image = np.full((64, 128, 3), 200, np.uint8)
    road = np.full((64, 128), ROAD)
    car = np.full((64, 128), CAR)
    samples = [dict(context=image, ground_truth=road, oracle=road, copy_last=road, df3=car) for _ in range(2)]
    out = cv2.imread(str(fig4(samples, tmp_path / "fig4.png")))
    ph = PANEL_PX * 64 // 128
    assert out.shape == (2 * ph + TITLE_PX, 5 * PANEL_PX, 3)  # 2 rows x (context, gt, oracle, copy-last, DF³)
    mid_row = TITLE_PX + ph + ph // 2
    assert out[mid_row, 4 * PANEL_PX + PANEL_PX // 2].tolist() == bgr(PALETTE[CAR])  # DF³ column, 2nd row
    assert out[mid_row, 2 * PANEL_PX + PANEL_PX // 2].tolist() == bgr(PALETTE[ROAD])  # oracle column
    samples[0]["baseline"] = car  # the baseline column appears where given
    assert cv2.imread(str(fig4(samples, tmp_path / "fig4b.png"))).shape == (2 * ph + TITLE_PX, 6 * PANEL_PX, 3)
    with pytest.raises(ValueError, match="samples need"):
        fig4([dict(context=image)], tmp_path / "x.png")


def test_candidate_actions_figure_puts_each_action_on_its_own_row(tmp_path):
    """One row per candidate action: context, then per horizon the rendered future, its truth (only where given)
    and the forecast under that action, each in its own colours."""
    image = np.full((32, 64, 3), 200, np.uint8)
    road, car = np.full((32, 64), ROAD), np.full((32, 64), CAR)
    rows = [{"label": "logged", "future": {1: image, 3: image}, "truth": {3: road}, "forecast": {1: road, 3: road}},
            {"label": "stop", "future": {1: image, 3: image}, "truth": {3: car}, "forecast": {1: car, 3: car}}]
    out = cv2.imread(str(candidate_actions_figure(image, rows, tmp_path / "candidates.png")))
    ph = PANEL_PX * 32 // 64
    # columns: context, rendered t+1, forecast t+1, rendered t+3, true t+3, forecast t+3 (no truth at t+1)
    assert out.shape == (2 * ph + TITLE_PX, 6 * PANEL_PX, 3)
    for r, cls in enumerate((ROAD, CAR)):
        y = TITLE_PX + r * ph + ph // 2
        for c in (2, 4, 5):
            assert out[y, c * PANEL_PX + PANEL_PX // 2].tolist() == bgr(PALETTE[cls]), (r, c)
        assert out[y, 3 * PANEL_PX + PANEL_PX // 2].tolist() == [200, 200, 200]  # the rendered future
    shorter = candidate_actions_figure(image, rows, tmp_path / "t1.png", horizons=[1])
    assert cv2.imread(str(shorter)).shape == (2 * ph + TITLE_PX, 3 * PANEL_PX, 3)
    with pytest.raises(ValueError, match=r"row 1 \('stop'\) has no forecast at t\+\[3\]"):
        candidate_actions_figure(image, [rows[0], {**rows[1], "forecast": {1: car}}], tmp_path / "x.png")


def test_pca_colours_follow_feature_structure_and_are_shared(tmp_path):
    """Four kinds of patch (column bands) -> four distinct colours; forecast patches that hold the same features
    as true ones (shifted) get exactly their colours; prefix tokens are left out."""
    torch.manual_seed(0)
    grid, C, prefix = (4, 8), 32, 5
    kinds = torch.randn(4, C)
    band = (torch.arange(8) // 2).repeat(4)  # [h*w]: column band of each patch
    patches = kinds[band] + 0.01 * torch.randn(32, C)
    true = torch.cat([torch.randn(prefix, C) * 10, patches])[None]
    forecast = true.clone()
    forecast[:, prefix:] = torch.roll(true[:, prefix:].reshape(1, 4, 8, C), 2, dims=2).reshape(1, 32, C)
    t_rgb, f_rgb = pca_rgb([true, forecast], grid)
    colours = [t_rgb[0, :, 2 * k : 2 * k + 2].reshape(-1, 3) for k in range(4)]
    for k, c in enumerate(colours):
        assert np.abs(c - c.mean(0)).max() < 0.1, k  # one kind of feature, one colour
        for other in colours[:k]:
            assert np.abs(c.mean(0) - other.mean(0)).max() > 0.3  # different features, different colours
    np.testing.assert_allclose(f_rgb[0], np.roll(t_rgb[0], 2, axis=1), atol=1e-5)
    out = cv2.imread(str(feature_pca(true, forecast, grid, tmp_path / "pca.png")))
    assert out.shape == (PANEL_PX * 4 // 8 + TITLE_PX, 2 * PANEL_PX, 3)


def log_run(run_dir: Path, metrics: dict[int, dict[str, float]]) -> None:
    """Write a metrics.csv with Lightning's own CSVLogger (<run>/csv/metrics.csv, as the configs set it)."""
    logger = CSVLogger(save_dir=str(run_dir), name="csv", version="")
    for step, values in metrics.items():
        logger.log_metrics(values, step=step)
    logger.save()


def test_training_curves_of_a_sweep(tmp_path):
    for job, offset in (("0", 0.0), ("1", 0.5)):
        log_run(tmp_path / "sweep" / job, {
            s: {"train/loss": 2.0 - 0.1 * s + offset, "train/cos": 0.1 * s, "lr-AdamW": 1e-3,
                "train/loss_dice_block_0": 1.0, **({"val/short/df3/miou": 10.0 * s, "val_class/car": 1.0}
                                                   if s % 2 else {})} for s in range(6)})  # fmt: skip
    runs = find_metrics_csvs(tmp_path / "sweep")
    assert [label for label, _ in runs] == ["0", "1"]
    out = cv2.imread(str(training_curves(tmp_path / "sweep", tmp_path / "curves.png")))
    # panels: train/loss, train/terms (cos), learning rate, val/miou -> 3 per row, 2 rows
    assert out.shape == (2 * 280, 3 * 400, 3)
    assert [metric_family(m) for m in ("train/loss", "train/nce", "val/mid/copy_last/miou", "val/miou",
                                       "val_class/car", "train/loss_mask_block_1")] == [
        "train/loss", "train/terms", "val/miou", "val/miou", None, None]
    with pytest.raises(FileNotFoundError, match="no csv/metrics.csv"):
        training_curves(tmp_path / "empty", tmp_path / "x.png")


def test_demo_and_planner_figures_from_a_checkpoint_dir(tmp_path):
    from df3.cli.pipeline import demo_figures
    from df3.cli.planner import make_figure

    demo = tmp_path / "demo"
    cfg = tiny_cfg(tmp_path)
    save_forecasting_checkpoint(cfg, demo / "checkpoints" / "forecaster.ckpt")
    # the run's world, as its training wrote it: a root read from a checkpoint is never written to
    DF3DataModule(cfg["data"]["root"], synthetic=cfg["data"]["synthetic"]).prepare_data()
    log_run(demo / "segmentation", {0: {"train/loss": 3.0}, 1: {"train/loss": 2.0, "val/miou": 4.0}})
    log_run(demo / "forecasting", {0: {"train/loss": 1.0, "train/cos": 0.2}})
    paths = demo_figures(demo / "checkpoints", tmp_path / "figures")
    assert [p.name for p in paths] == ["fig4.png", "feature_pca.png", "training_curves.png"]
    f4 = cv2.imread(str(paths[0]))
    # the tiny world has 2 validation snippets at 64x128; its window is 64x64 (3 windows per frame)
    assert f4.shape == (2 * PANEL_PX // 2 + TITLE_PX, 5 * PANEL_PX, 3)
    assert cv2.imread(str(paths[1])).shape == (3 * PANEL_PX + TITLE_PX, 2 * PANEL_PX, 3)  # 3 windows, 4x4 grid
    assert cv2.imread(str(paths[2])).shape == (280, 3 * 400, 3)  # train/loss, train/terms, val/miou
    # python -m df3.cli.planner: the checkpoint's own first val snippet streamed with the cost-map hook; 3 rows of
    # 8 panels (frame, forecasts t+1 / t+3, oracle t+3, four cost maps), 176 px wide, 64x128 frames -> 88 px high
    planner = make_figure(demo / "checkpoints", tmp_path / "planner.png", num_frames=10)
    assert cv2.imread(str(planner)).shape == (3 * 88 + TITLE_PX, 8 * 176, 3)
