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

    python -m df3.ceiling outputs/demo/checkpoints/forecaster.ckpt [--split val] [--json ceiling.json]
    python -m df3.ceiling --labels 16      # the same question on the exact labels, no backbone (label_ceilings)
"""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from df3.data import synthetic as S
from df3.data.cityscapes import LABEL_ID_TO_TRAIN_ID, CityscapesSequences
from df3.data.datamodule import collate
from df3.fusion.warp import warp
from df3.lit.common import stitch
from df3.lit.forecasting import patch_cosine
from df3.metrics import SegmentationMetrics, bootstrap_gap_closed, sample_confusions
from df3.results import gap_closed

ROWS = ("oracle", "copy_last", "warp_ego", "warp_true", "df3")


def snippet_index(cfg: S.SyntheticCityConfig) -> dict[tuple[str, str, int], tuple[str, int]]:
    """(split, index) of every snippet, keyed by (city, sequence, annotated frame number) as the reader names it."""
    index = {}
    for split, i in S.all_sequences(cfg):
        city, seq, start = S.snippet_location(cfg, split, i)
        index[(city, seq, start + S.ANNOTATED_INDEX)] = (split, i)
    return index


@functools.lru_cache(maxsize=128)
def _frame_geometry(world_json: str, split: str, index: int, t: int,
                    ego_speed: tuple[float, ...] | None = None) -> tuple[S.SnippetPlan, dict]:
    """(plan, surface / depth / billboard maps) of one rendered frame; cached: both horizons score frame 19."""
    speed = None if ego_speed is None else np.array(ego_speed)
    renderer = S.renderer_of(S.SyntheticCityConfig.from_dict(json.loads(world_json)), split, index, speed)
    return renderer.plan, renderer.frame(t)


def cell_flows(world: S.SyntheticCityConfig, split: str, index: int, to_t: int, from_t: int,
               patch: int, ego_speed: np.ndarray | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """The flows of frame ``to_t`` since ``from_t`` that the two warp rows use, averaged over each patch cell, in
    cells: {"warp_ego": [1, 2, h, w], "warp_true": [1, 2, h, w]}. ``ego_speed`` ([30] m/frame): the camera driven
    that way instead of as logged (a counterfactual drive: warp_ego is then f_T moved by the commanded motion)."""
    speed = None if ego_speed is None else tuple(float(v) for v in ego_speed)
    plan, geometry = _frame_geometry(json.dumps(world.to_dict(), sort_keys=True), split, index, to_t, speed)
    cam = S.Camera.of(world)
    return {name: F.avg_pool2d(torch.from_numpy(S.true_flow(cam, plan, geometry, to_t, from_t,
                                                             ego_only=name == "warp_ego"))[None], patch) / patch
            for name in ("warp_ego", "warp_true")}  # fmt: skip


@torch.no_grad()
def warp_ceilings(module, horizon: str = "short", split: str = "val", batch_size: int = 8) -> dict:
    """Rows ``{method, horizon, miou, mo_miou, feature_cos, per_class}`` for ``ROWS`` on ``split`` of the module's world.

    module: a ForecastingModule with a segmenter, trained on ``data.source=synthetic``.
    """
    cfg = module.cfg["data"]
    if cfg.get("source") != "synthetic":
        raise ValueError(f"warp ceilings need the synthetic world's trajectories; this run has data.source="
                         f"{cfg.get('source')!r}")
    if module.segmenter is None:
        raise ValueError("warp ceilings read out through the stage-1 segmenter; this checkpoint has none")
    world = S.SyntheticCityConfig.from_dict(cfg["synthetic"])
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
    confusions: dict[str, list[torch.Tensor]] = {m: [] for m in ROWS}  # per sample, for the bootstrap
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
        flows = {"warp_ego": [], "warp_true": []}
        for b in range(last.shape[0]):
            split_index = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
            offset = int(batch["annotated_frame_id"][b]) - S.ANNOTATED_INDEX  # frame number of plan index 0
            to_t = int(batch["target_frame_ids"][b, -1]) - offset
            from_t = int(batch["context_frame_ids"][b, -1]) - offset
            for name, flow in cell_flows(world, *split_index, to_t, from_t, patch).items():
                flows[name].append(flow)
        tokens = {"oracle": target, "copy_last": last, "df3": module.rollout_batch(batch, context, 1)[:, -1]}
        last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)  # [B, C, h, w]
        for name, flow in flows.items():
            moved = warp(last_map, torch.cat(flow).to(last_map))
            tokens[name] = torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)
        for name, t in tokens.items():
            pred = stitch(module.segmenter.semantic_logits(t, module.window), layout).argmax(1)
            metrics[name].update(pred, batch["label"])
            confusions[name].append(sample_confusions(pred, batch["label"]))
            if name != "oracle":
                cosines[name].append(patch_cosine(t, target, P))
    rows = []  # the project's row format (df3.results), one per ROWS entry
    for name in ROWS:
        m = metrics[name].compute()
        row = {"method": name, "horizon": horizon, "miou": float(m["miou"]), "mo_miou": float(m["mo_miou"]),
               "per_class": {k: float(v) for k, v in m["per_class"].items() if v == v}}
        if name in cosines:
            row["feature_cos"] = float(torch.cat(cosines[name]).mean())
        rows.append(row)
    per_sample = {m: torch.cat(c) for m, c in confusions.items()}
    spread = {m: {k: bootstrap_gap_closed(per_sample, m, k) for k in ("miou", "mo_miou")}
              for m in ("warp_ego", "warp_true", "df3")}  # fmt: skip
    return {"horizon": horizon, "split": split, "samples": len(ds), "rows": rows, "gap_closed": spread}


def label_ceilings(world: S.SyntheticCityConfig, split: str = "val", snippets: int = 16, patch: int = 8,
                   to_t: int = S.ANNOTATED_INDEX, steps: int = 1, stride: int = 3) -> dict:  # fmt: skip
    """The same question on the exact labels, no backbone: how close do per-cell class shares of frame ``to_t``
    come from the last context frame's, moved by the true flow at cell resolution (what the feature ceilings and
    MACF's warp do) or at pixel resolution then pooled? Mean L1 distance of the [20, h, w] class shares (0 =
    identical, 2 = disjoint), over the first ``snippets`` snippets of ``split``; ``steps`` context strides ahead."""
    cam, from_t = S.Camera.of(world), to_t - steps * stride
    dist: dict[str, list[float]] = {"copy_last": [], "warp_cells": [], "warp_pixels_then_pool": []}

    def shares(label: torch.Tensor) -> torch.Tensor:  # trainIds [H, W] (255 -> 19) -> per-pixel one-hot [1, 20, H, W]
        return F.one_hot(label.long().clamp(max=19), 20).permute(2, 0, 1)[None].float()

    for index in range(snippets):
        r = S.renderer_of(world, split, index)
        frames = {t: r.frame(t) for t in (from_t, to_t)}
        src, dst = (shares(torch.from_numpy(LABEL_ID_TO_TRAIN_ID[frames[t]["label"]])) for t in (from_t, to_t))
        flow = torch.from_numpy(S.true_flow(cam, r.plan, frames[to_t], to_t, from_t))[None]  # [1, 2, H, W] px
        target = F.avg_pool2d(dst, patch)
        moved = {"copy_last": F.avg_pool2d(src, patch),
                 "warp_cells": warp(F.avg_pool2d(src, patch), F.avg_pool2d(flow, patch) / patch),
                 "warp_pixels_then_pool": F.avg_pool2d(warp(src, flow), patch)}  # fmt: skip
        for name, cells in moved.items():
            dist[name].append(float((cells - target).abs().sum(1).mean()))
    return {"split": split, "snippets": snippets, "patch": patch, "from_t": from_t, "to_t": to_t,
            "l1": {k: sum(v) / len(v) for k, v in dist.items()}}


def format_ceilings(result: Mapping) -> str:
    rows, h = result["rows"], result["horizon"]
    spread = result.get("gap_closed", {})
    lines = [f"warp ceilings, {h} horizon, {result['split']} ({result['samples']} samples; gap closed with its 95 % "
             f"bootstrap interval over the samples)",
             "| row | mIoU | MO-mIoU | gap closed mIoU % | gap closed MO % | feature cos |", "|---|---|---|---|---|---|"]

    def closed(method: str, key: str) -> str:
        if method in ("oracle", "copy_last"):
            return "–"
        b = spread.get(method, {}).get(key)
        if b is None:
            g = gap_closed(rows, h, key, method=method)
            return "–" if g is None else f"{g:.0f}"
        return f"{b['value']:.0f} [{b['low']:.0f}, {b['high']:.0f}]"

    for r in rows:
        cos = f"{r['feature_cos']:.3f}" if "feature_cos" in r else "–"
        lines.append(f"| {r['method']} | {r['miou']:.1f} | {r['mo_miou']:.1f} | {closed(r['method'], 'miou')} | "
                     f"{closed(r['method'], 'mo_miou')} | {cos} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from df3.lit.checkpoint import load_forecasting

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", nargs="?", help="a forecasting checkpoint trained on the synthetic world")
    parser.add_argument("--labels", type=int, default=0, metavar="N",
                        help="instead: the label ceilings (label_ceilings) of the default world on N val snippets")
    parser.add_argument("--split", default="val")
    parser.add_argument("--horizon", default="both", choices=["short", "mid", "both"])
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    if args.labels:
        results = [label_ceilings(S.default_config(), args.split, args.labels, steps=k) for k in (1, 3)]
        for r in results:
            print(f"t+{(r['to_t'] - r['from_t']) // 3} ({r['from_t']} -> {r['to_t']}), {r['snippets']} {r['split']} "
                  f"snippets, mean L1 of per-cell class shares: "
                  + ", ".join(f"{k} {v:.3f}" for k, v in r["l1"].items()))
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
        return
    if args.checkpoint is None:
        parser.error("a checkpoint is needed (or --labels N)")
    module, _ = load_forecasting(args.checkpoint)
    horizons = ["short", "mid"] if args.horizon == "both" else [args.horizon]
    results = [warp_ceilings(module, h, args.split) for h in horizons]
    for r in results:
        print(format_ceilings(r) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
