"""Figures: the paper's Fig. 4 (segmentations of oracle / copy-last / DF³), the multi-task figure (one forecast read
as segmentation, depth and normals), feature PCA, training curves, the planner figure of docs/deployment.md, the
candidate-actions figure of docs/actions.md, and the tiles of df3-predict's video.

Matplotlib through its object API on the Agg canvas (no pyplot state, no display). Figures have fixed pixel sizes
(``dpi`` x inches, no tight bounding box), so a caller knows what it gets: a panel is ``PANEL_PX`` wide.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from df3.data.cityscapes import PALETTE
from df3.data.depth_normals import DEPTH_CAP_M
from df3.data.transforms import denormalize

DPI = 100
PANEL_PX = 256  # width of one image panel
TITLE_PX = 32  # band above the first row for column titles
FIG4_COLUMNS = {  # sample key -> column title, in the paper's order
    "context": "context frame (last)",
    "ground_truth": "ground truth",
    "oracle": "oracle",
    "copy_last": "copy-last",
    "df3": "DF³",
    "baseline": "DINO-Foresight",
}
CURVE_PANEL_PX = (400, 280)
_LUT = np.zeros((256, 3), np.uint8)
_LUT[: len(PALETTE)] = np.asarray(PALETTE, np.uint8)  # trainIds 0..18; anything else (255 = ignore) black


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def colorize(class_map) -> np.ndarray:
    """[H, W] trainIds -> [H, W, 3] uint8 RGB in the Cityscapes palette; ignore (255) and unknown ids black."""
    ids = _numpy(class_map)
    return _LUT[np.clip(ids, 0, 255).astype(np.uint8)]


def overlay(image: np.ndarray, class_map, alpha: float = 0.5) -> np.ndarray:
    """Blend a segmentation's colours over an RGB uint8 image of the same size."""
    colours = colorize(class_map)
    if colours.shape != image.shape:
        raise ValueError(f"overlay: class map {colours.shape[:2]} and image {image.shape[:2]} differ in size")
    return cv2.addWeighted(image, 1.0 - alpha, colours, alpha, 0.0)


def to_image(frame: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """A normalised frame [3, H, W] back to RGB uint8 [H, W, 3]."""
    x = denormalize(frame.detach().float().cpu(), mean, std).clamp(0, 1)
    return (x.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def _new_figure(width_px: int, height_px: int, dpi: int = DPI) -> Figure:
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path, colors: int | None = None) -> Path:
    """Write a PNG; ``colors``: quantise to that many palette colours (3-4x smaller files, for docs/)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if colors is None:
        fig.savefig(path, dpi=fig.dpi, facecolor="white")
        return path
    from PIL import Image

    fig.set_facecolor("white")
    fig.canvas.draw()
    rgb = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])
    rgb.quantize(colors, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def _panel_grid(fig: Figure, rows: int, cols: int, panel: tuple[int, int], top: int, gap: int = 2) -> list[list]:
    """Axes of a rows x cols grid of image panels (w, h pixels each) below a ``top`` band, axis-free."""
    W, H = fig.get_size_inches() * fig.dpi
    axes = []
    for r in range(rows):
        row = []
        for c in range(cols):
            x0, y0 = c * panel[0] + gap / 2, H - top - (r + 1) * panel[1] + gap / 2
            ax = fig.add_axes((x0 / W, y0 / H, (panel[0] - gap) / W, (panel[1] - gap) / H))
            ax.set_axis_off()
            row.append(ax)
        axes.append(row)
    return axes


def _panel_height(image_hw: Sequence[int], width: int = PANEL_PX) -> int:
    return max(1, round(width * image_hw[0] / image_hw[1]))


# --------------------------------------------------------------------------------------------------------
# Fig. 4
# --------------------------------------------------------------------------------------------------------


def fig4(samples: Sequence[Mapping], path: str | Path, titles: Mapping[str, str] | None = None) -> Path:
    """The paper's Fig. 4: one row per sample; columns context frame (last), ground truth, oracle, copy-last,
    DF³, and the baseline where a sample has one (``FIG4_COLUMNS``).

    A sample maps ``context`` to an RGB uint8 image [H, W, 3] and the other keys to [H, W] trainId maps
    (``ground_truth`` may hold 255 = ignore, drawn black). The figure is ``PANEL_PX`` per column wide and
    ``rows * PANEL_PX * H / W + TITLE_PX`` high.
    """
    if not samples:
        raise ValueError("fig4: no samples")
    titles = {**FIG4_COLUMNS, **(titles or {})}
    columns = [k for k in FIG4_COLUMNS if any(k in s for s in samples)]
    missing = [k for k in ("context", "df3") if k not in columns]
    if missing:
        raise ValueError(f"fig4: samples need {missing}; got keys {sorted(samples[0])}")
    return _sample_panels(samples, columns, titles, lambda key, v: np.asarray(v) if key == "context" else colorize(v),
                          path)


def _sample_panels(samples: Sequence[Mapping], columns: Sequence[str], titles: Mapping[str, str], image_of,
                   path: str | Path) -> Path:
    """One row per sample, one ``PANEL_PX``-wide panel per column (``titles[key]`` above the first row), at the
    aspect of ``samples[0]["context"]``; ``image_of(key, value)`` -> RGB uint8. A sample without a column's key
    leaves that panel empty."""
    hw = np.asarray(samples[0]["context"]).shape[:2]
    ph = _panel_height(hw)
    fig = _new_figure(PANEL_PX * len(columns), ph * len(samples) + TITLE_PX)
    axes = _panel_grid(fig, len(samples), len(columns), (PANEL_PX, ph), TITLE_PX)
    for r, sample in enumerate(samples):
        for c, key in enumerate(columns):
            if r == 0:
                axes[r][c].set_title(titles[key], fontsize=9, pad=3)
            if key in sample:
                axes[r][c].imshow(image_of(key, sample[key]), interpolation="nearest")
    return _save(fig, path)


MULTITASK_COLUMNS = {  # sample key -> column title: frame T, then each task's truth and DF³'s t+1 forecast
    "context": "frame T",
    "ground_truth": "segmentation, truth",
    "df3": "DF³, t+1",
    "depth_truth": "depth, truth",
    "depth_df3": "DF³, t+1",
    "normals_truth": "normals, truth",
    "normals_df3": "DF³, t+1",
}


def depth_rgb(depth, max_depth: float) -> np.ndarray:
    """[H, W] metres -> [H, W, 3] uint8: log depth on matplotlib's magma, one scale for every panel (1 m bright to
    ``max_depth`` dark; a street's 3-30 m spread over most of it); invalid (0) black."""
    from matplotlib import colormaps

    d = _numpy(depth).astype(np.float64)
    valid = d > 0
    scale = 1.0 - np.log(np.clip(d, 1.0, max_depth)) / np.log(max_depth)
    rgb = (colormaps["magma"](np.clip(scale, 0, 1))[..., :3] * 255 + 0.5).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def normals_rgb(normals) -> np.ndarray:
    """[3, H, W] unit normals (0 = invalid) -> [H, W, 3] uint8, the pseudo-label encoding c = 255 (n + 1) / 2;
    invalid black."""
    n = _numpy(normals).astype(np.float64)
    rgb = np.clip(np.round(255 * (n + 1) / 2), 0, 255).astype(np.uint8).transpose(1, 2, 0)
    rgb[np.linalg.norm(n, axis=0) < 0.5] = 0
    return rgb


def multitask_figure(samples: Sequence[Mapping], path: str | Path, max_depth: float) -> Path:
    """One forecast read three ways: per sample (row), frame T, then the segmentation, depth and normals of the true
    frame T+1 next to those read out of DF³'s t+1 forecast (``MULTITASK_COLUMNS``; a task a sample lacks is left
    out). Keys: ``context`` RGB uint8 [H, W, 3]; ``ground_truth``, ``df3`` trainIds [H, W]; ``depth_*`` metres
    [H, W] (0 invalid); ``normals_*`` [3, H, W]."""
    if not samples:
        raise ValueError("multitask_figure: no samples")
    columns = [k for k in MULTITASK_COLUMNS if all(k in s for s in samples)]
    if "context" not in columns or len(columns) < 3:
        raise ValueError(f"multitask_figure: samples need 'context' and a task's truth and forecast; got keys "
                         f"{sorted(samples[0])}")

    def image_of(key: str, value) -> np.ndarray:
        if key == "context":
            return np.asarray(value)
        if key.startswith("depth"):
            return depth_rgb(value, max_depth)
        return normals_rgb(value) if key.startswith("normals") else colorize(value)

    return _sample_panels(samples, columns, MULTITASK_COLUMNS, image_of, path)


# --------------------------------------------------------------------------------------------------------
# feature PCA
# --------------------------------------------------------------------------------------------------------


def pca_rgb(token_sets: Sequence[torch.Tensor], grid: Sequence[int], seed: int = 0) -> list[np.ndarray]:
    """First three principal components of patch features, fitted jointly on every set, as RGB.

    token_sets: each [B, N, C] (or [N, C]) L1 tokens, patches last (``[prefix | h*w]``) -> each [B, h, w, 3]
    in [0, 1], with one colour scale shared by all sets (so equal features get equal colours).
    """
    h, w = int(grid[0]), int(grid[1])
    patches = []
    for t in token_sets:
        t = t.detach().float().cpu()
        t = t[None] if t.dim() == 2 else t
        if t.dim() != 3 or t.shape[1] < h * w:
            raise ValueError(f"feature_pca: tokens must be [B, N, C] with N >= {h}*{w} patches, got {tuple(t.shape)}")
        patches.append(t[:, -h * w :])
    X = torch.cat([p.flatten(0, 1) for p in patches])  # [M, C]
    q = min(3, *X.shape)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # pca_lowrank is randomised
        _, _, V = torch.pca_lowrank(X, q=q, center=True, niter=6)
    proj = (X - X.mean(0)) @ V[:, :q]  # [M, q]
    proj = proj * torch.sign(proj[proj.abs().argmax(0), torch.arange(q)])  # fix each component's sign
    lo, hi = torch.quantile(proj, 0.01, dim=0), torch.quantile(proj, 0.99, dim=0)
    rgb = ((proj - lo) / (hi - lo).clamp(min=1e-8)).clamp(0, 1)
    if q < 3:
        rgb = torch.cat([rgb, rgb.new_zeros(rgb.shape[0], 3 - q)], 1)
    out, start = [], 0
    for p in patches:
        n = p.shape[0] * h * w
        out.append(rgb[start : start + n].reshape(p.shape[0], h, w, 3).numpy())
        start += n
    return out


def feature_pca(true_tokens: torch.Tensor, forecast_tokens: torch.Tensor, grid: Sequence[int],
                path: str | Path, titles: Sequence[str] = ("true L1 features", "DF³ forecast")) -> Path:
    """True and forecast L1 patch features side by side as the RGB of their first three joint principal
    components (``torch.pca_lowrank``). tokens: [B, N, C] or [N, C]; one row per sample."""
    true_rgb, fc_rgb = pca_rgb([true_tokens, forecast_tokens], grid)
    if true_rgb.shape != fc_rgb.shape:
        raise ValueError(f"feature_pca: true {true_rgb.shape[:1]} and forecast {fc_rgb.shape[:1]} samples differ")
    ph = _panel_height(grid)
    rows = true_rgb.shape[0]
    fig = _new_figure(2 * PANEL_PX, rows * ph + TITLE_PX)
    axes = _panel_grid(fig, rows, 2, (PANEL_PX, ph), TITLE_PX)
    for r in range(rows):
        for c, (rgb, title) in enumerate(zip((true_rgb, fc_rgb), titles)):
            axes[r][c].imshow(rgb[r], interpolation="nearest")
            if r == 0:
                axes[r][c].set_title(title, fontsize=9, pad=3)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------------------
# training curves
# --------------------------------------------------------------------------------------------------------


def metric_family(name: str) -> str | None:
    """The panel a logged metric goes to (None: not plotted).

    ``train/loss`` alone; the other ``train/*`` terms together; ``val/**/<m>`` by its last part (every
    horizon and method of ``miou`` in one panel); learning rates together; per-class IoU and deep-supervision
    terms (``_block_``) are left out.
    """
    if name in ("epoch", "step") or "_block_" in name or name.startswith("val_class/"):
        return None
    if name.startswith("lr-"):
        return "learning rate"
    parts = name.split("/")
    if parts[0] == "train":
        return "train/loss" if name == "train/loss" else "train/terms"
    if parts[0] == "val":
        return f"val/{parts[-1]}"
    return parts[0]


def read_metrics_csv(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """A Lightning CSVLogger ``metrics.csv`` -> metric -> [(step, value)] (empty cells skipped)."""
    series: dict[str, list[tuple[int, float]]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if not row.get("step"):
                continue
            step = int(float(row["step"]))
            for key, value in row.items():
                if key in ("step", "epoch") or value in ("", None):
                    continue
                series.setdefault(key, []).append((step, float(value)))
    return series


def find_metrics_csvs(run_or_sweep_dir: str | Path | Sequence[str | Path]) -> list[tuple[str, Path]]:
    """(run label, metrics.csv) of a run dir (``<run>/csv/metrics.csv``), of every run below a sweep dir, or of
    each of a list of dirs."""
    if isinstance(run_or_sweep_dir, (str, Path)):
        roots = [Path(run_or_sweep_dir)]
    else:
        roots = [Path(p) for p in run_or_sweep_dir]
    found = []
    for root in roots:
        if (root / "csv" / "metrics.csv").is_file():
            found.append((root.name, root / "csv" / "metrics.csv"))
            continue
        for csv_path in sorted(root.glob("**/csv/metrics.csv")):
            found.append((str(csv_path.parent.parent.relative_to(root)) or root.name, csv_path))
    if not found:
        raise FileNotFoundError(f"training_curves: no csv/metrics.csv under {[str(r) for r in roots]} (runs log "
                                "there with logger=csv)")
    return found


def training_curves(run_or_sweep_dir: str | Path | Sequence[str | Path], path: str | Path) -> Path:
    """Curves of the CSV logs of a run or of every job of a sweep: one panel per metric family
    (``metric_family``), one line per run and metric, against the global step. Panels are
    ``CURVE_PANEL_PX`` each, three to a row."""
    families: dict[str, list[tuple[str, list[tuple[int, float]]]]] = {}
    runs = find_metrics_csvs(run_or_sweep_dir)
    for label, csv_path in runs:
        for metric, points in read_metrics_csv(csv_path).items():
            family = metric_family(metric)
            if family is not None and points:
                name = metric if len(runs) == 1 else f"{label}: {metric}"
                families.setdefault(family, []).append((name, points))
    if not families:
        raise ValueError(f"training_curves: the logs {[str(p) for _, p in runs]} hold no plottable metrics")
    names = sorted(families, key=lambda f: (not f.startswith("train"), f))
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    pw, ph = CURVE_PANEL_PX
    fig = _new_figure(cols * pw, rows * ph)
    for i, family in enumerate(names):
        r, c = divmod(i, cols)
        ax = fig.add_axes(((c * pw + 0.16 * pw) / (cols * pw), 1 - (r + 1) / rows + 0.16 / rows,
                           0.78 / cols, 0.70 / rows))
        for name, points in families[family]:
            steps, values = zip(*sorted(points))
            ax.plot(steps, values, marker="o" if len(points) < 30 else None, markersize=3, linewidth=1, label=name)
        ax.set_title(family, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=5, loc="best")
    return _save(fig, path)


# --------------------------------------------------------------------------------------------------------
# streaming: df3-predict's tiles and the planner figure
# --------------------------------------------------------------------------------------------------------


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    """Write ``text`` on a dark band at the top of an RGB tile (in place)."""
    h, w = tile.shape[:2]
    scale = max(0.35, min(1.2, w / 640))
    thickness = max(1, round(scale * 1.5))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    band = min(h, th + base + 6)
    tile[:band, : min(w, tw + 8)] = (tile[:band, : min(w, tw + 8)] * 0.35).astype(np.uint8)
    cv2.putText(tile, text, (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return tile


def stream_frame(image: np.ndarray, result, alpha: float = 0.5, tile_width: int | None = 640,
                 horizons: Sequence[int] | None = None) -> np.ndarray:
    """df3-predict's output frame: the current frame with its segmentation, then the forecast segmentation at
    each horizon over the current frame ("t+1", "t+3"), or a warm-up tile while the stream is not ready.

    image: RGB uint8 [H, W, 3] (the frame as pushed); result: its ``StreamResult`` -> RGB uint8 [h, n * w, 3],
    tiles scaled to ``tile_width`` (never enlarged; None = the frame's width). A result with depth (a stream with a
    depth read-out) adds a second row: the frame's depth and each forecast's (``depth_rgb``, one scale to
    ``DEPTH_CAP_M``), so the canvas is [2h, n * w, 3].
    """
    horizons = list(result.forecast_segmentations) if horizons is None else list(horizons)
    if image.shape[:2] != tuple(result.input_size):
        image = cv2.resize(image, (result.input_size[1], result.input_size[0]), interpolation=cv2.INTER_AREA)
    tiles = [_label(overlay(image, result.segmentation, alpha), f"t={result.frame_index}")]
    for h in horizons:
        if h in result.forecast_segmentations:
            tiles.append(_label(overlay(image, result.forecast_segmentations[h], alpha), f"t+{h}"))
        else:
            tile = (image * 0.25).astype(np.uint8)
            _label(tile, f"t+{h}")
            text = result.message
            scale = max(0.3, min(1.0, image.shape[1] / 520))
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
            org = (max(2, (image.shape[1] - tw) // 2), (image.shape[0] + th) // 2)
            cv2.putText(tile, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
    canvas = np.concatenate(tiles, 1)
    rows = 1
    if getattr(result, "depth", None) is not None:  # the ONNX runner's results have no depth
        depths = [_label(depth_rgb(result.depth, DEPTH_CAP_M), f"depth t={result.frame_index}")]
        for h in horizons:
            depth = result.forecast_depths.get(h)
            depths.append(_label(np.zeros_like(image) if depth is None else depth_rgb(depth, DEPTH_CAP_M),
                                 f"depth t+{h}"))
        canvas, rows = np.concatenate([canvas, np.concatenate(depths, 1)], 0), 2
    if tile_width and image.shape[1] > tile_width:
        h = round(image.shape[0] * tile_width / image.shape[1])
        canvas = cv2.resize(canvas, (tile_width * len(tiles), rows * h), interpolation=cv2.INTER_AREA)
    return canvas


def cost_panel(ax, cost, title: str | None = None):
    """A cost map [rows, cols] in [0, 1] (green free, red blocked)."""
    ax.imshow(_numpy(cost), cmap="RdYlGn_r", vmin=0.0, vmax=1.0, interpolation="nearest", aspect="auto")
    if title:
        ax.set_title(title, fontsize=8, pad=2)


def planner_figure(frames: Sequence[np.ndarray], results: Sequence, path: str | Path, horizon: int = 3,
                   rows: int = 3, panel_px: int = 176, colors: int | None = 128) -> Path:
    """docs/deployment.md's figure: frames streamed through a forecaster with ``CostMapPlanner`` attached.

    ``frames`` [F] RGB uint8 [H, W, 3] and the stream's ``results`` [F] (``StreamingForecaster.push``, horizons
    1 and H = ``horizon``, a ``cost_map`` hook).
    One row per shown frame t: the frame with its segmentation, DF³'s forecast
    segmentations at t+1 and t+H, the true frame t+H's own segmentation (oracle), then the cost maps of t, t+1,
    t+H and the oracle t+H. ``colors`` quantises the PNG (None: full colour). ``python -m df3.cli.planner`` makes
    it from a checkpoint.
    """
    H = horizon
    shown = [i for i, r in enumerate(results) if r.ready and i + H < len(results)]
    if not shown:
        raise ValueError(f"planner_figure: {len(frames)} frames leave no ready frame t with a true t+{H}; "
                         f"stream at least num_context + {H} frames")
    shown = [shown[round(k)] for k in np.linspace(0, len(shown) - 1, min(rows, len(shown)))]
    hw = frames[0].shape[:2]
    ph = _panel_height(hw, panel_px)
    cols = 8
    fig = _new_figure(cols * panel_px, len(shown) * ph + TITLE_PX)
    axes = _panel_grid(fig, len(shown), cols, (panel_px, ph), TITLE_PX)
    titles = ["t: frame + segmentation", "DF³ forecast t+1", f"DF³ forecast t+{H}", f"true t+{H} (oracle)",
              "cost t", "cost t+1 (DF³)", f"cost t+{H} (DF³)", f"cost t+{H} (oracle)"]
    for r, i in enumerate(shown):
        res, future = results[i], results[i + H]
        img = frames[i]
        segs = [res.segmentation, res.forecast_segmentations[1], res.forecast_segmentations[H], future.segmentation]
        costs = [res.hooks["cost_map"][0], res.hooks["cost_map"][1], res.hooks["cost_map"][H],
                 future.hooks["cost_map"][0]]
        for c, seg in enumerate(segs):
            axes[r][c].imshow(overlay(img if c < 3 else frames[i + H], seg), interpolation="nearest")
        for c, cost in enumerate(costs):
            cost_panel(axes[r][4 + c], cost)
        for c in range(cols):
            if r == 0:
                axes[r][c].set_title(titles[c], fontsize=8, pad=2)
        axes[r][0].text(2, 2, f"t={i}", color="white", fontsize=7, va="top",
                        bbox=dict(facecolor="black", alpha=0.5, pad=1, linewidth=0))
    return _save(fig, path, colors=colors)


# --------------------------------------------------------------------------------------------------------
# imagine before acting: forecasts under candidate actions (docs/actions.md)
# --------------------------------------------------------------------------------------------------------


def candidate_actions_figure(context: np.ndarray, rows: Sequence[Mapping], path: str | Path,
                             horizons: Sequence[int] | None = None, panel_px: int = PANEL_PX,
                             colors: int | None = None) -> Path:
    """One snippet's forecasts under K candidate actions beside the futures rendered under those actions.

    One row per candidate; columns: the last context frame (shared by every row, with the row's ``label`` on it),
    then per horizon h the frame rendered at t+h under the candidate, its true segmentation (a column only where a
    row has one) and the forecast segmentation under the same candidate.

    context: RGB uint8 [H, W, 3]; each row ``{"label": str, "future": {h: RGB uint8 [H, W, 3]},
    "truth": {h: [H, W] trainIds, 255 ignore} (optional), "forecast": {h: [H, W] trainIds}}``. ``horizons``
    defaults to the first row's forecast horizons; ``colors`` quantises the PNG (None: full colour).
    """
    if not rows:
        raise ValueError("candidate_actions_figure: no candidate rows")
    horizons = sorted(rows[0]["forecast"]) if horizons is None else [int(h) for h in horizons]
    for r, row in enumerate(rows):
        for key in ("future", "forecast"):
            missing = [h for h in horizons if h not in row.get(key, {})]
            if missing:
                raise ValueError(f"candidate_actions_figure: row {r} ({row.get('label')!r}) has no {key} at "
                                 f"t+{missing}; horizons {horizons}")
    columns = [("context", None)]
    for h in horizons:
        columns += [("future", h)] + ([("truth", h)] if any(h in row.get("truth", {}) for row in rows) else [])
        columns += [("forecast", h)]
    titles = {"context": lambda h: "t: last context frame", "future": lambda h: f"rendered t+{h}",
              "truth": lambda h: f"true t+{h}", "forecast": lambda h: f"DF³ forecast t+{h}"}
    ph = _panel_height(np.asarray(context).shape[:2], panel_px)
    fig = _new_figure(panel_px * len(columns), ph * len(rows) + TITLE_PX)
    axes = _panel_grid(fig, len(rows), len(columns), (panel_px, ph), TITLE_PX)
    for r, row in enumerate(rows):
        for c, (key, h) in enumerate(columns):
            ax = axes[r][c]
            if r == 0:
                ax.set_title(titles[key](h), fontsize=8, pad=2)
            if key == "context":
                ax.imshow(np.asarray(context), interpolation="nearest")
                ax.text(2, 2, str(row.get("label", r)), color="white", fontsize=7, va="top",
                        bbox=dict(facecolor="black", alpha=0.5, pad=1, linewidth=0))
            elif key == "future":
                ax.imshow(np.asarray(row["future"][h]), interpolation="nearest")
            elif h in row.get(key, {}):
                ax.imshow(colorize(row[key][h]), interpolation="nearest")
    return _save(fig, path, colors=colors)
