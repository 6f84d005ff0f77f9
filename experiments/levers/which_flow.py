"""Which link limits DF³ at t+1 (docs/results.md): the same forecaster with its warp branch's flow
replaced by a given one (the world's exact motion, the camera's motion only, a DIS optical flow of the last two
frames), f_T warped by the exact motion, by the exact motion of the previous step (constant velocity) and by DIS;
and the mean end-point error (in patches) of each flow against the exact motion, on all cells and on the cells of
moving objects (where the exact motion differs from the camera's by more than a quarter patch).

    python experiments/levers/which_flow.py outputs/demo/checkpoints/forecaster.ckpt
"""

import sys

import torch
from torch.utils.data import DataLoader

from df3.data import synthetic
from df3.data.cityscapes import CityscapesSequences
from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.ceiling import cell_flows, snippet_index
from df3.eval.metrics import _metric, bootstrap_gap_closed, sample_confusions
from df3.fusion.pixel_flow import dis_cell_flow  # model.pixel_flow's prior, untrained here
from df3.fusion.warp import warp
from df3.lit.build import load_forecasting

torch.set_num_threads(2)
module, cfg = load_forecasting(sys.argv[1], horizon="short")
module.eval()
d = cfg["data"]
world = synthetic.SyntheticCityConfig.from_dict(d["synthetic"])
snippets = snippet_index(world)
ds = CityscapesSequences(
    d["root"],
    "val",
    "eval",
    horizon="short",
    image_size=d["image_size"],
    num_context=d["num_context"],
    eval_stride=d["eval_stride"],
    augment=False,
)
patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens
grid = (d["image_size"][0] // patch, d["image_size"][1] // patch)
wb = module.forecaster.fusion.warp
orig = wb.flow
seen_flow = []


def replaced(q, motion=None, known_flow=None):
    own = orig(q, motion)
    seen_flow.append(own)
    return own if known_flow is None else known_flow


wb.flow = replaced
epe = {"all": [], "objects": []}

dis_cells = lambda prev, cur: dis_cell_flow(prev[None], cur[None], patch, module.backbone.mean, module.backbone.std)[
    0
].T.unflatten(1, grid)
names = (
    "oracle",
    "copy_last",
    "warp_true",
    "warp_cv_true",
    "warp_cv_dis",
    "df3",
    "df3_true_flow",
    "df3_ego_flow",
    "df3_cv_dis",
)
conf = {k: [] for k in names}
with torch.no_grad():
    for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
        context, layout = module.encode_clip(batch, "frames")
        tb = {
            **batch,
            "target_frames": batch["target_frames"][:, -1:],
            "target_frame_ids": batch["target_frame_ids"][:, -1:],
        }
        target = module.encode_clip(tb, "target_frames")[0][:, 0]
        last = context[:, -1]
        flows = {"warp_ego": [], "warp_true": [], "cv_true": [], "cv_dis": []}
        for b in range(last.shape[0]):
            si = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
            off = int(batch["annotated_frame_id"][b]) - synthetic.ANNOTATED_INDEX
            cells = cell_flows(
                world,
                *si,
                int(batch["target_frame_ids"][b, -1]) - off,
                int(batch["context_frame_ids"][b, -1]) - off,
                patch,
                seen=True,
            )
            cells.pop("seen")
            for n, f in cells.items():
                flows[n].append(f)
            ft_, fp_ = int(batch["context_frame_ids"][b, -1]) - off, int(batch["context_frame_ids"][b, -2]) - off
            flows["cv_true"].append(cell_flows(world, *si, ft_, fp_, patch)["warp_true"])
            flows["cv_dis"].append(dis_cells(batch["frames"][b, -2], batch["frames"][b, -1])[None])
        ft, fe = torch.cat(flows["warp_true"]).to(last), torch.cat(flows["warp_ego"]).to(last)
        lm = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)
        wt = torch.cat([last[:, :P], warp(lm, ft).flatten(2).transpose(1, 2)], 1)
        hw = grid[0] * grid[1]
        fcv, fdis = torch.cat(flows["cv_true"]).to(last), torch.cat(flows["cv_dis"]).to(last)
        kdis = fdis.flatten(2).transpose(1, 2)
        kcv = fcv.flatten(2).transpose(1, 2)
        kt = ft.flatten(2).transpose(1, 2)  # [B, 2, h, w] -> [B, hw, 2]
        ke = fe.flatten(2).transpose(1, 2)
        seen_flow.clear()
        own_fc = module.forecaster(context)
        own = seen_flow[0]
        err = (own - kt).norm(dim=-1)
        obj = (kt - ke).norm(dim=-1) > 0.25
        epe["all"].append(err.flatten())
        epe["objects"].append(err[obj])
        epe.setdefault("ego_vs_true_objects", []).append((ke - kt).norm(dim=-1)[obj])
        epe.setdefault("zero_vs_true_objects", []).append(kt.norm(dim=-1)[obj])
        epe.setdefault("cv_true_vs_true_objects", []).append((kcv - kt).norm(dim=-1)[obj])
        epe.setdefault("cv_dis_vs_true_objects", []).append((kdis - kt).norm(dim=-1)[obj])
        epe.setdefault("cv_dis_vs_true_all", []).append((kdis - kt).norm(dim=-1).flatten())
        epe.setdefault("cv_true_vs_true_all", []).append((kcv - kt).norm(dim=-1).flatten())
        wcv = torch.cat([last[:, :P], warp(lm, fcv).flatten(2).transpose(1, 2)], 1)
        wdis = torch.cat([last[:, :P], warp(lm, fdis).flatten(2).transpose(1, 2)], 1)
        toks = {
            "oracle": target,
            "copy_last": last,
            "warp_true": wt,
            "warp_cv_true": wcv,
            "warp_cv_dis": wdis,
            "df3_cv_dis": module.forecaster(context, known_flow=kdis),
            "df3": own_fc,
            "df3_true_flow": module.forecaster(context, known_flow=kt),
            "df3_ego_flow": module.forecaster(context, known_flow=ke),
        }
        for k, t in toks.items():
            pred = stitch_windows(module.segmenter.semantic_logits(t, module.window), layout).argmax(1)
            conf[k].append(sample_confusions(pred, batch["label"]))
per = {k: torch.cat(v) for k, v in conf.items()}
print(
    "flow error (cells, mean):",
    {k: round(float(torch.cat(v).mean()), 3) for k, v in epe.items()},
    "object cells:",
    int(torch.cat(epe["objects"]).numel()),
    "of",
    int(torch.cat(epe["all"]).numel()),
)
for k in names:
    m = {
        met: round(float(_metric(per, k, torch.ones(1, per[k].shape[0], dtype=torch.float64), met)), 1)
        for met in ("miou", "mo_miou")
    }
    g = (
        {
            met: tuple(round(bootstrap_gap_closed(per, k, met)[x]) for x in ("value", "low", "high"))
            for met in ("miou", "mo_miou")
        }
        if k not in ("oracle", "copy_last")
        else ""
    )
    print(k, m, g, flush=True)
