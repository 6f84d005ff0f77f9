"""How much of the copy-last -> oracle gap can warping reach? Warp ceilings on the synthetic world.

The synthetic world knows its own motion (camera and object trajectories, df3.data.synthetic), so the last
context frame's L1 features can be warped by the *true* motion to the scored frame and read out by the same
frozen stage-1 segmenter as the other rows. Two rows come out of it:

- ``warp_ego``: f_T warped by the flow the camera's own motion gives every pixel (as if the whole world were
  static; sky and the ego hood stay put).
- ``warp_true``: f_T backward-warped by the true destination flow of every patch cell (the camera's motion for
  the static world, and each object's own motion added where that object is at the scored frame).

Neither is a method (both read the generator's trajectories, which a forecaster never sees); they measure how
much a motion-compensated copy of f_T can recover at this patch grid, which bounds any warp-based fusion and
tells apart "the forecaster does not find the motion" from "moving patch features does not give the future
features" (content entering the view, disocclusions, sub-patch shifts a ViT is not equivariant to).

Every row is scored twice: on all pixels, and on the pixels whose content was visible in the last context frame
(``seen``: in view and not hidden behind something nearer, df3.data.synthetic.seen_before). No warp of f_T can
bring back what f_T never showed (a backward warp copies the occluder into the background it uncovers), so the
second scoring is the one that asks "is what was in view predictable from the motion?".

    python -m df3.cli.ceiling outputs/demo/checkpoints/forecaster.ckpt [--split val] [--json ceiling.json]
    python -m df3.cli.ceiling --labels 16      # the same question on the exact labels, no backbone (label_ceilings)
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from df3.data import synthetic
from df3.data.cityscapes import (
    CLASS_NAMES,
    IGNORE_INDEX,
    LABEL_ID_TO_TRAIN_ID,
    MOVING_CLASS_IDS,
    CityscapesSequences,
)
from df3.data.datamodule import collate
from df3.data.depth_normals import DEPTH_CAP_M
from df3.data.windows import stitch_windows
from df3.eval.dense import SCORES, depth_stats, normal_stats
from df3.eval.metrics import (
    SegmentationMetrics,
    bootstrap_gap_closed,
    labels_at,
    sample_confusions,
    scores_from_confusion,
)
from df3.eval.results import gap_closed
from df3.fusion.warp import warp
from df3.lit.forecasting import patch_cosine

ROWS = ("oracle", "copy_last", "warp_ego", "warp_true", "df3")


def snippet_index(cfg: synthetic.SyntheticCityConfig) -> dict[tuple[str, str, int], tuple[str, int]]:
    """(split, index) of every snippet, keyed by (city, sequence, annotated frame number) as the reader names it."""
    index = {}
    for split, i in synthetic.all_sequences(cfg):
        city, seq, start = synthetic.snippet_location(cfg, split, i)
        index[(city, seq, start + synthetic.ANNOTATED_INDEX)] = (split, i)
    return index


@functools.lru_cache(maxsize=128)
def _frame_geometry(world_json: str, split: str, index: int, t: int,
                    ego_speed: tuple[float, ...] | None = None) -> tuple[synthetic.SnippetPlan, dict]:
    """(plan, surface / depth / billboard maps) of one rendered frame; cached: both horizons score frame 19."""
    speed = None if ego_speed is None else np.array(ego_speed)
    renderer = synthetic.renderer_of(synthetic.SyntheticCityConfig.from_dict(json.loads(world_json)), split, index,
                                     speed)
    return renderer.plan, renderer.frame(t)


def cell_flows(world: synthetic.SyntheticCityConfig, split: str, index: int, to_t: int, from_t: int, patch: int,
               ego_speed: np.ndarray | None = None, seen: bool = False) -> dict[str, torch.Tensor]:  # fmt: skip
    """The flows of frame ``to_t`` since ``from_t`` that the two warp rows use, averaged over each patch cell, in
    cells: {"warp_ego": [1, 2, h, w], "warp_true": [1, 2, h, w]}; with ``seen``, also "seen": [H, W] bool, the pixels
    of frame ``to_t`` whose content was visible in frame ``from_t`` (seen_before, from the same true flow).
    ``ego_speed`` ([30] m/frame): the camera driven that way instead of as logged (a counterfactual drive:
    warp_ego is then f_T moved by the commanded motion)."""
    speed = None if ego_speed is None else tuple(float(v) for v in ego_speed)
    key = json.dumps(world.to_dict(), sort_keys=True)
    plan, geometry = _frame_geometry(key, split, index, to_t, speed)
    cam = synthetic.Camera.of(world)
    pixel = {name: synthetic.true_flow(cam, plan, geometry, to_t, from_t, ego_only=name == "warp_ego")
             for name in ("warp_ego", "warp_true")}  # [2, H, W] pixels each
    out = {name: F.avg_pool2d(torch.from_numpy(f)[None], patch) / patch for name, f in pixel.items()}
    if seen:
        g_from = _frame_geometry(key, split, index, from_t, speed)[1]
        out["seen"] = torch.from_numpy(synthetic.seen_before(geometry, g_from, pixel["warp_true"], cam.hood_row))
    return out


@torch.no_grad()
def warp_ceilings(module, horizon: str = "short", split: str = "val", batch_size: int = 8) -> dict:
    """Rows ``{method, horizon, miou, mo_miou, feature_cos, per_class}`` for ``ROWS`` on ``split`` of the module's
    world.

    module: a ForecastingModule with a segmenter, trained on ``data.source=synthetic``.
    """
    cfg = module.run_config["data"]
    if cfg.get("source") != "synthetic":
        raise ValueError(f"warp ceilings need the synthetic world's trajectories; this run has data.source="
                         f"{cfg.get('source')!r}")
    if module.segmenter is None:
        raise ValueError("warp ceilings read out through the stage-1 segmenter; this checkpoint has none")
    world = synthetic.SyntheticCityConfig.from_dict(cfg["synthetic"])
    snippets = snippet_index(world)
    ds = CityscapesSequences(cfg["root"], split, "eval", horizon=horizon, image_size=cfg["image_size"],
                             num_context=cfg["num_context"], eval_stride=cfg["eval_stride"], augment=False,
                             actions=bool(cfg.get("actions")))
    if tuple(ds.image_size) != tuple(world.image_size):
        raise ValueError(f"warp ceilings need data.image_size == data.synthetic.image_size (the trajectories are in "
                         f"the written frames' pixels); got {ds.image_size} and {world.image_size}")
    patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens
    grid = (ds.image_size[0] // patch, ds.image_size[1] // patch)
    metrics = {m: SegmentationMetrics() for m in ROWS}
    metrics_seen = {m: SegmentationMetrics() for m in ROWS}  # the same, on the pixels visible in f_T
    confusions: dict[str, list[torch.Tensor]] = {m: [] for m in ROWS}  # per sample, for the bootstrap
    confusions_seen: dict[str, list[torch.Tensor]] = {m: [] for m in ROWS}
    seen_pixels = [0, 0]  # visible in f_T, all labelled
    cosines: dict[str, list[torch.Tensor]] = {m: [] for m in ROWS[1:]}
    module.eval()
    for batch in DataLoader(ds, batch_size=batch_size, collate_fn=collate):
        context, layout = module.encode_clip(batch, "frames")  # [B', T, N, C]
        if layout.num_windows != 1:
            raise ValueError("warp ceilings are computed on whole frames (one window)")
        last_target = {**batch, "target_frames": batch["target_frames"][:, -1:],
                       "target_frame_ids": batch["target_frame_ids"][:, -1:]}
        target = module.encode_clip(last_target, "target_frames")[0][:, 0]
        last = context[:, -1]
        flows: dict[str, list[torch.Tensor]] = {"warp_ego": [], "warp_true": []}
        seen = []
        for b in range(last.shape[0]):
            split_index = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
            offset = int(batch["annotated_frame_id"][b]) - synthetic.ANNOTATED_INDEX  # frame number of plan index 0
            to_t = int(batch["target_frame_ids"][b, -1]) - offset
            from_t = int(batch["context_frame_ids"][b, -1]) - offset
            cells = cell_flows(world, *split_index, to_t, from_t, patch, seen=True)
            seen.append(cells.pop("seen"))
            for name, flow in cells.items():
                flows[name].append(flow)
        seen = torch.stack(seen).to(batch["label"].device)
        if seen.shape != batch["label"].shape:
            raise ValueError(f"warp ceilings score at the world's resolution (data.score_at=model); labels are "
                             f"{tuple(batch['label'].shape[1:])}, the world's frames {tuple(seen.shape[1:])}")
        label_seen = batch["label"].masked_fill(~seen, IGNORE_INDEX)
        seen_pixels[0] += int((label_seen != IGNORE_INDEX).sum())
        seen_pixels[1] += int((batch["label"] != IGNORE_INDEX).sum())
        tokens = {"oracle": target, "copy_last": last, "df3": module.rollout_batch(batch, context, 1)[:, -1]}
        last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)  # [B, C, h, w]
        for name, flow in flows.items():
            moved = warp(last_map, torch.cat(flow).to(last_map))
            tokens[name] = torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)
        for name, t in tokens.items():
            pred = stitch_windows(module.segmenter.semantic_logits(t, module.window), layout).argmax(1)
            metrics[name].update(pred, batch["label"])
            confusions[name].append(sample_confusions(pred, batch["label"]))
            metrics_seen[name].update(pred, label_seen)
            confusions_seen[name].append(sample_confusions(pred, label_seen))
            if name != "oracle":
                cosines[name].append(patch_cosine(t, target, P))
    rows = []  # the project's row format (df3.eval.results), one per ROWS entry
    for name in ROWS:
        m, ms = metrics[name].compute(), metrics_seen[name].compute()
        row = {"method": name, "horizon": horizon, "miou": float(m["miou"]), "mo_miou": float(m["mo_miou"]),
               "per_class": {k: float(v) for k, v in m["per_class"].items() if v == v},
               "seen": {"miou": float(ms["miou"]), "mo_miou": float(ms["mo_miou"])}}
        if name in cosines:
            row["feature_cos"] = float(torch.cat(cosines[name]).mean())
        rows.append(row)
    def spread(confs: Mapping[str, list[torch.Tensor]]) -> dict:
        per_sample = {m: torch.cat(c) for m, c in confs.items()}
        return {m: {k: bootstrap_gap_closed(per_sample, m, k) for k in ("miou", "mo_miou")}
                for m in ("warp_ego", "warp_true", "df3")}  # fmt: skip

    return {"horizon": horizon, "split": split, "samples": len(ds), "rows": rows, "gap_closed": spread(confusions),
            "seen": {"share": seen_pixels[0] / max(seen_pixels[1], 1), "gap_closed": spread(confusions_seen)}}


LABEL_ROWS = ("oracle_cells", "copy_last", "warp_cells", "warp_pixels_then_pool", "copy_last_pixels", "warp_pixels")


def label_ceilings(world: synthetic.SyntheticCityConfig, split: str = "val", snippets: int = 16, patch: int = 8,
                   to_t: int = synthetic.ANNOTATED_INDEX, steps: int = 1, stride: int = 3) -> dict:  # fmt: skip
    """The same question on the exact labels, no backbone: how close does frame ``to_t`` come from the last
    context frame's labels, moved by the true flow at cell resolution (what the feature ceilings and MACF's warp
    do) or at pixel resolution? Over the first ``snippets`` snippets of ``split``, ``steps`` context strides ahead:

    - ``l1``: mean L1 distance of the per-cell class shares [20, h, w] to frame ``to_t``'s (0 identical, 2 disjoint);
    - ``scores``: mIoU / MO-mIoU at the frame's resolution of each row, on all pixels and on the pixels visible in
      the source frame (``seen``, seen_before). Cell rows are per-cell class shares upsampled like a prediction
      (df3.eval.metrics.labels_at): ``oracle_cells`` (frame to_t's own shares: the best any per-cell read-out can do),
      ``copy_last``, ``warp_cells`` (shares warped by the cell-averaged flow), ``warp_pixels_then_pool``; pixel
      rows are scored as they are: ``copy_last_pixels``, ``warp_pixels`` (the exact labels warped by the exact
      flow, whose oracle is 100)."""
    cam, from_t = synthetic.Camera.of(world), to_t - steps * stride
    dist: dict[str, list[float]] = {"copy_last": [], "warp_cells": [], "warp_pixels_then_pool": []}
    K = len(CLASS_NAMES)
    confusions = {scope: {k: torch.zeros(K, K, dtype=torch.long) for k in LABEL_ROWS} for scope in ("all", "seen")}
    visible = [0, 0]
    wrong = {"copy_last_pixels": 0, "warp_pixels": 0, "warp_pixels_unseen": 0}  # pixel errors, counted

    def shares(label: torch.Tensor) -> torch.Tensor:  # trainIds [H, W] (255 -> 19) -> per-pixel one-hot [1, 20, H, W]
        return F.one_hot(label.long().clamp(max=19), 20).permute(2, 0, 1)[None].float()

    for index in range(snippets):
        r = synthetic.renderer_of(world, split, index)
        frames = {t: r.frame(t) for t in (from_t, to_t)}
        y = torch.from_numpy(LABEL_ID_TO_TRAIN_ID[frames[to_t]["label"]]).long()  # [H, W]
        src, dst = (shares(torch.from_numpy(LABEL_ID_TO_TRAIN_ID[frames[t]["label"]])) for t in (from_t, to_t))
        pixel_flow = synthetic.true_flow(cam, r.plan, frames[to_t], to_t, from_t)
        flow = torch.from_numpy(pixel_flow)[None]  # [1, 2, H, W] px
        target = F.avg_pool2d(dst, patch)
        moved = {"copy_last": F.avg_pool2d(src, patch),
                 "warp_cells": warp(F.avg_pool2d(src, patch), F.avg_pool2d(flow, patch) / patch),
                 "warp_pixels_then_pool": F.avg_pool2d(warp(src, flow), patch)}  # fmt: skip
        for name, cells in moved.items():
            dist[name].append(float((cells - target).abs().sum(1).mean()))
        preds = {"oracle_cells": labels_at(target[:, :K], y.shape)[0],
                 **{k: labels_at(v[:, :K], y.shape)[0] for k, v in moved.items()},
                 "copy_last_pixels": src[0, :K].argmax(0), "warp_pixels": warp(src, flow)[0, :K].argmax(0)}
        seen = torch.from_numpy(synthetic.seen_before(frames[to_t], frames[from_t], pixel_flow, cam.hood_row))
        labelled = y != IGNORE_INDEX
        visible[0] += int((seen & labelled).sum())
        visible[1] += int(labelled.sum())
        for name in ("copy_last_pixels", "warp_pixels"):
            wrong[name] += int(((preds[name] != y) & labelled).sum())
        wrong["warp_pixels_unseen"] += int(((preds["warp_pixels"] != y) & labelled & ~seen).sum())
        for scope, keep in (("all", labelled), ("seen", labelled & seen)):
            for name, pred in preds.items():
                confusions[scope][name] += torch.bincount(y[keep] * K + pred[keep], minlength=K * K).view(K, K)
    def summary(cm: torch.Tensor) -> dict:
        sc = scores_from_confusion(cm, CLASS_NAMES, MOVING_CLASS_IDS)
        return {"miou": float(sc["miou"]), "mo_miou": float(sc["mo_miou"]),
                "per_class": {k: float(v) for k, v in sc["per_class"].items() if v == v}}

    scores = {scope: {name: summary(cm) for name, cm in rows.items()} for scope, rows in confusions.items()}
    return {"split": split, "snippets": snippets, "patch": patch, "from_t": from_t, "to_t": to_t,
            "l1": {k: sum(v) / len(v) for k, v in dist.items()}, "scores": scores,
            "visible_share": visible[0] / max(visible[1], 1),
            "pixel_errors": {"copy_last": wrong["copy_last_pixels"] / max(visible[1], 1),
                             "warp_pixels": wrong["warp_pixels"] / max(visible[1], 1),
                             "warp_pixels_at_unseen": wrong["warp_pixels_unseen"] / max(wrong["warp_pixels"], 1)}}


def exact_dense(frame: Mapping) -> tuple[torch.Tensor, torch.Tensor]:
    """A rendered frame's exact depth [H, W] (0 on the sky, the hood and beyond the cap, as the world writes it)
    and normals [3, H, W] (df3.data.synthetic.geometry.surface_normals)."""
    surface = frame["surface"]
    invalid = np.isin(surface, (synthetic.geometry.SKY, synthetic.geometry.HOOD)) | ~(frame["depth"] <= DEPTH_CAP_M)
    depth = torch.from_numpy(np.where(invalid, 0.0, frame["depth"]).astype(np.float32))
    normals = synthetic.geometry.surface_normals(surface, frame["side"])
    return depth, torch.from_numpy(normals).permute(2, 0, 1).contiguous()


def dense_cell_ceilings(world: synthetic.SyntheticCityConfig, split: str = "val", snippets: int = 16,
                        patch: int = 8, to_t: int = synthetic.ANNOTATED_INDEX) -> dict:
    """The best a per-cell read-out of the exact depth and normals does (the counterpart of ``oracle_cells``): each
    cell predicts one depth (the median of its valid pixels) and one normal (their mean, normalised), upsampled
    bilinearly as ``df3.dense_readout`` upsamples its heads' outputs, scored with df3.eval.dense's metrics on frame
    ``to_t`` of the first ``snippets`` snippets. -> {"depth": {abs_rel, rmse, delta1}, "normals": {mean_angle,
    within_11_25}}."""
    sums = {"depth": 0.0, "normals": 0.0}
    for index in range(snippets):
        depth, normals = exact_dense(synthetic.renderer_of(world, split, index).frame(to_t))
        H, W = depth.shape
        cells = depth.unfold(0, patch, patch).unfold(1, patch, patch).reshape(H // patch, W // patch, -1)
        valid = cells > 0
        median = torch.where(valid, cells, torch.nan).nanmedian(-1).values
        median = torch.where(valid.any(-1), median, torch.nanmedian(median))  # a cell with no valid pixel
        pred_depth = F.interpolate(median[None, None], size=(H, W), mode="bilinear", align_corners=False)[0]
        mean_normal = F.avg_pool2d(normals[None], patch)
        pred_normals = F.normalize(F.interpolate(mean_normal, size=(H, W), mode="bilinear", align_corners=False),
                                   dim=1)
        sums["depth"] = sums["depth"] + depth_stats(pred_depth, depth[None]).sum(0)
        sums["normals"] = sums["normals"] + normal_stats(pred_normals, normals[None]).sum(0)
    return {task: {k: float(v) for k, v in SCORES[task](sums[task]).items()} for task in sums}


def format_label_ceilings(result: Mapping) -> str:
    """The label ceilings as a table: mIoU / MO-mIoU and the share of the copy-last -> oracle gap each row closes
    (cell rows against oracle_cells, pixel rows against the exact labels, 100), on all and on visible pixels."""
    r = result
    lines = [f"label ceilings, t+{(r['to_t'] - r['from_t']) // 3} (frame {r['from_t']} -> {r['to_t']}), "
             f"{r['snippets']} "
             f"{r['split']} snippets, {r['patch']}-px cells; 'visible': the {100 * r['visible_share']:.1f} % of "
             f"labelled pixels whose content was visible in frame {r['from_t']}",
             f"pixels labelled wrong: copy-last {100 * r['pixel_errors']['copy_last']:.1f} %, the exact warp "
             f"{100 * r['pixel_errors']['warp_pixels']:.1f} %, "
             f"{100 * r['pixel_errors']['warp_pixels_at_unseen']:.0f} % of "
             f"the exact warp's errors at pixels not visible in frame {r['from_t']}",
             "| row | mIoU | MO-mIoU | gap closed % | visible: mIoU | MO-mIoU | gap closed % | L1 of cell shares |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip

    def closed(scope: str, name: str) -> str:
        rows = r["scores"][scope]
        top, base = ((rows["oracle_cells"], rows["copy_last"]) if "pixels" not in name or name.endswith("pool")
                     else ({"miou": 100.0, "mo_miou": 100.0}, rows["copy_last_pixels"]))
        if name in ("oracle_cells", "copy_last", "copy_last_pixels"):
            return "–"
        return " / ".join(f"{100 * (rows[name][k] - base[k]) / max(top[k] - base[k], 1e-9):.0f}"
                          for k in ("miou", "mo_miou"))

    for name in LABEL_ROWS:
        a, v = r["scores"]["all"][name], r["scores"]["seen"][name]
        l1 = r["l1"].get(name)
        lines.append(f"| {name} | {a['miou']:.1f} | {a['mo_miou']:.1f} | {closed('all', name)} | {v['miou']:.1f} | "
                     f"{v['mo_miou']:.1f} | {closed('seen', name)} | {'–' if l1 is None else f'{l1:.3f}'} |")
    per_class = r["scores"]["all"]["oracle_cells"]["per_class"]
    lines.append("oracle_cells IoU per class (all pixels): " + ", ".join(f"{k} {v:.0f}" for k, v in per_class.items()))
    return "\n".join(lines)


def format_ceilings(result: Mapping) -> str:
    rows, h = result["rows"], result["horizon"]
    seen = result.get("seen")
    lines = [f"warp ceilings, {h} horizon, {result['split']} ({result['samples']} samples; gap closed with its 95 % "
             f"bootstrap interval over the samples)"]
    if seen:
        lines.append(f"'in view': scored only on the {100 * seen['share']:.1f} % of pixels whose content was visible "
                     f"in the last context frame (not out of view, not hidden behind something nearer)")
    lines += ["| row | mIoU | MO-mIoU | gap closed mIoU % | gap closed MO % |"
              + (" in view: mIoU | MO | gap closed mIoU % | gap closed MO % |" if seen else "") + " feature cos |",
              "|---|---|---|---|---|" + ("---|---|---|---|" if seen else "") + "---|"]

    def closed(spread: Mapping, method: str, key: str) -> str:
        if method in ("oracle", "copy_last"):
            return "–"
        b = spread.get(method, {}).get(key)
        if b is None:
            g = gap_closed(rows, h, key, method=method)
            return "–" if g is None else f"{g:.0f}"
        return f"{b['value']:.0f} [{b['low']:.0f}, {b['high']:.0f}]"

    for r in rows:
        cos = f"{r['feature_cos']:.3f}" if "feature_cos" in r else "–"
        cells = [r["method"], f"{r['miou']:.1f}", f"{r['mo_miou']:.1f}",
                 closed(result.get("gap_closed", {}), r["method"], "miou"),
                 closed(result.get("gap_closed", {}), r["method"], "mo_miou")]
        if seen:
            cells += [f"{r['seen']['miou']:.1f}", f"{r['seen']['mo_miou']:.1f}",
                      closed(seen["gap_closed"], r["method"], "miou"),
                      closed(seen["gap_closed"], r["method"], "mo_miou")]
        lines.append("| " + " | ".join([*cells, cos]) + " |")
    return "\n".join(lines)
