"""How much of the copy-last -> oracle gap can warping reach? Warp ceilings on the synthetic world.

The synthetic world knows its own motion (camera and object trajectories, df3.data.synthetic), so the last
context frame's L1 features can be warped by the *true* motion to the scored frame and read out by the same
frozen stage-1 segmenter as the other rows. Two rows come out of it:

- ``warp_ego``: f_T shifted by the true camera displacement (the static world; sky stays put).
- ``warp_true``: f_T backward-warped by the true destination flow of every patch cell (camera for the static
  world, each object's own displacement where that object is at the scored frame, zero on sky).

Neither is a method (both read the generator's trajectories, which a forecaster never sees); they measure how
much a motion-compensated copy of f_T can recover at this patch grid, which bounds any warp-based fusion and
tells apart "the forecaster does not find the motion" from "moving patch features does not give the future
features" (content entering the view, disocclusions, sub-patch shifts a ViT is not equivariant to).

    python -m df3.ceiling outputs/demo/checkpoints/forecaster.ckpt [--split val] [--json ceiling.json]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from df3.data import synthetic as S
from df3.data.cityscapes import CLASS_NAMES, MOVING_CLASS_IDS, CityscapesSequences
from df3.data.datamodule import collate
from df3.fusion.warp import warp
from df3.lit.common import stitch
from df3.lit.forecasting import patch_cosine
from df3.metrics import SegmentationMetrics
from df3.results import gap_closed

ROWS = ("oracle", "copy_last", "warp_ego", "warp_true", "df3")
SKY_TRAIN_ID = CLASS_NAMES.index("sky")


def snippet_plans(cfg: S.SyntheticCityConfig) -> dict[tuple[str, str, int], S.SnippetPlan]:
    """Every snippet's trajectories, keyed by (city, sequence, annotated frame number) as the reader names it."""
    plans = {}
    for split, index in S._all_sequences(cfg):
        city, seq, start = S.snippet_location(cfg, split, index)
        plans[(city, seq, start + S.ANNOTATED_INDEX)] = S.plan_of(cfg, split, index)
    return plans


def true_flow(plan: S.SnippetPlan, label: np.ndarray, to_t: int, from_t: int, ego_only: bool = False) -> np.ndarray:
    """Horizontal pixel flow [H, W] at frame ``to_t`` (destination), displacement since frame ``from_t``.

    label: trainIds [H, W] of frame ``to_t``. The static world moves by minus the camera's displacement, sky not at
    all; a moving-class pixel inside an object's box at ``to_t`` moves with that object (the nearest box wins, as
    the renderer draws far to near). Vertical motion is zero in this world.
    """
    H, W = label.shape
    flow = np.full((H, W), -(plan.camera[to_t] - plan.camera[from_t]), np.float32)
    flow[label == SKY_TRAIN_ID] = 0.0
    if ego_only:
        return flow
    moving = np.isin(label, list(MOVING_CLASS_IDS))
    for i in sorted(range(len(plan.objects)), key=lambda i: (plan.objects[i].bottom, i)):
        o = plan.objects[i]
        left = o.left(to_t, plan.camera)
        x0, x1 = int(max(0, round(left))), int(min(W, round(left + o.width)))
        y0, y1 = max(0, o.bottom + 1 - o.height), min(H, o.bottom + 1)
        if x1 > x0 and y1 > y0:
            box = moving[y0:y1, x0:x1]
            flow[y0:y1, x0:x1][box] = left - o.left(from_t, plan.camera)
    return flow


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
    plans = snippet_plans(world)
    ds = CityscapesSequences(cfg["root"], split, "eval", horizon=horizon, image_size=cfg["image_size"],
                             num_context=cfg["num_context"], eval_stride=cfg["eval_stride"], augment=False)
    if tuple(ds.image_size) != tuple(world.image_size):
        raise ValueError(f"warp ceilings need data.image_size == data.synthetic.image_size (the trajectories are in "
                         f"the written frames' pixels); got {ds.image_size} and {world.image_size}")
    patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens
    grid = (ds.image_size[0] // patch, ds.image_size[1] // patch)
    metrics = {m: SegmentationMetrics() for m in ROWS}
    cosines: dict[str, list[torch.Tensor]] = {m: [] for m in ROWS[1:]}
    module.eval()
    for batch in DataLoader(ds, batch_size=batch_size, collate_fn=collate):
        context, layout = module.encode_clip(batch, "frames")  # [B', T, N, C]
        if layout.num_windows != 1:
            raise ValueError("warp ceilings are computed on whole frames (one window)")
        steps = batch["target_frames"].shape[1]
        last_target = {**batch, "target_frames": batch["target_frames"][:, -1:],
                       "target_frame_ids": batch["target_frame_ids"][:, -1:]}
        target = module.encode_clip(last_target, "target_frames")[0][:, 0]
        last = context[:, -1]
        flows = {"warp_ego": [], "warp_true": []}
        for b in range(last.shape[0]):
            plan = plans[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
            offset = int(batch["annotated_frame_id"][b]) - S.ANNOTATED_INDEX  # frame number of plan index 0
            to_t = int(batch["target_frame_ids"][b, -1]) - offset
            from_t = int(batch["context_frame_ids"][b, -1]) - offset
            label = batch["label"][b].numpy()
            for name in flows:
                fx = true_flow(plan, label, to_t, from_t, ego_only=name == "warp_ego")
                flows[name].append(F.avg_pool2d(torch.from_numpy(fx)[None, None], patch) / patch)  # cells
        tokens = {"oracle": target, "copy_last": last,
                  "df3": module.forecaster.rollout(context, steps)[:, -1]}
        last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)  # [B, C, h, w]
        for name, fx in flows.items():
            fx = torch.cat(fx).to(last_map)
            moved = warp(last_map, torch.cat([fx, torch.zeros_like(fx)], 1))
            tokens[name] = torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)
        for name, t in tokens.items():
            logits = stitch(module.segmenter.semantic_logits(t, module.window), layout)
            metrics[name].update(logits.argmax(1), batch["label"])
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
    return {"horizon": horizon, "split": split, "samples": len(ds), "rows": rows}


def format_ceilings(result: Mapping) -> str:
    rows, h = result["rows"], result["horizon"]
    lines = [f"warp ceilings, {h} horizon, {result['split']} ({result['samples']} samples)",
             "| row | mIoU | MO-mIoU | gap closed mIoU % | gap closed MO % | feature cos |", "|---|---|---|---|---|---|"]
    for r in rows:
        cos = f"{r['feature_cos']:.3f}" if "feature_cos" in r else "–"
        closed = [gap_closed(rows, h, key, method=r["method"]) for key in ("miou", "mo_miou")]
        closed = ["–" if r["method"] in ("oracle", "copy_last") or g is None else f"{g:.0f}" for g in closed]
        lines.append(f"| {r['method']} | {r['miou']:.1f} | {r['mo_miou']:.1f} | {closed[0]} | {closed[1]} | {cos} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from df3.cli.runner import load_forecasting

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a forecasting checkpoint trained on the synthetic world")
    parser.add_argument("--split", default="val")
    parser.add_argument("--horizon", default="both", choices=["short", "mid", "both"])
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    module, _ = load_forecasting(args.checkpoint)
    horizons = ["short", "mid"] if args.horizon == "both" else [args.horizon]
    results = [warp_ceilings(module, h, args.split) for h in horizons]
    for r in results:
        print(format_ceilings(r) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
