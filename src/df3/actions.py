"""Action-conditioned DF³, measured (issue 16, docs/actions.md): does knowing what the ego will do pay?

``python -m df3.cli.actions`` trains stage 2 three times on the embedded default, observation-only
(``model.action=off``) and with the action at the prediction queries and in the fusion, and calls ``measure`` here:

- on the world's own val set, at t+1 and t+3: oracle, copy-last, ``warp_ego`` (f_T moved by the flow of the
  commanded camera motion, which on logged data is the logged one: df3.ceiling) and each model, in mIoU and
  MO-mIoU, with the share of the copy-last -> oracle gap closed and paired bootstrap intervals of the differences
  that decide the question (conditioned - observation-only, conditioned - warp_ego);
- on the counterfactual set (df3.data.synthetic.counterfactual: the same snippets driven as logged, braking to a
  stop, at twice the speed, after the context): every row scored against the future of each drive, the conditioned
  models given that drive's actions and, as a control, the logged ones (so it is the action, not the context,
  that moves the forecast), and ``warp_ego`` moved by that drive's camera motion;
- the GFLOPs of imagining one more candidate action against one full forecast (``forecast_candidates``).

All rows of one set read out through one frozen stage-1 segmenter (the modules must share it and the backbone).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from df3.ceiling import cell_flows, snippet_index
from df3.data import synthetic as S
from df3.data.cityscapes import CLASS_NAMES, MOVING_CLASS_IDS, CityscapesSequences
from df3.data.datamodule import collate
from df3.data.synthetic.counterfactual import COUNTERFACTUAL_DIR, COUNTERFACTUAL_MARKER
from df3.data.windows import clip_windows, stitch_windows
from df3.forecaster import flops_of
from df3.fusion.warp import warp
from df3.metrics import bootstrap_difference, bootstrap_gap_closed, sample_confusions, scores_from_confusion

BASE_ROWS = ("oracle", "copy_last", "warp_ego")
LOGGED = "@logged"  # suffix of a conditioned model's row given the logged actions on a counterfactual drive


def _check_shared_readout(modules: Mapping) -> None:
    first = next(iter(modules.values()))
    for name, m in modules.items():
        if m.segmenter is None:
            raise ValueError(f"model {name!r} has no stage-1 segmenter (stage.segmenter_ckpt): nothing reads it out")
        same = all(torch.equal(a, b) for a, b in zip(first.segmenter.state_dict().values(),
                                                     m.segmenter.state_dict().values()))
        if not same or m.window != first.window:
            raise ValueError(f"model {name!r} reads out through another segmenter or window than "
                             f"{next(iter(modules))!r}: the rows of one table must share one read-out")


def _encode(module, frames: torch.Tensor) -> torch.Tensor:
    # frames: [B, T, 3, H, W] -> L1 tokens [B, T, N, C] (one window; no feature cache: counterfactual frames share
    # their names with the logged ones)
    windows, layout = clip_windows(frames, module.window, module.stride)
    if layout.num_windows != 1:
        raise ValueError("the action measurement scores whole frames (one window, as df3.ceiling)")
    return module.backbone.encode_context(windows)


@torch.no_grad()
def score_set(modules: Mapping, dataset: CityscapesSequences, world: S.SyntheticCityConfig,
              ego_speed=None, logged: CityscapesSequences | None = None, batch_size: int = 8) -> dict:
    """Per-sample confusion matrices {row: [S, K, K]} of one eval set (``actions=True``).

    Rows: oracle, copy_last, warp_ego (f_T warped by the ego-only flow of the drive ``ego_speed(split, index)``
    gives, [30] m/frame, None = logged), every module on the set's own actions, and with ``logged`` (the same
    snippets as logged, in the same order) every conditioned module on the logged actions (``<name>@logged``).
    """
    _check_shared_readout(modules)
    ref = next(iter(modules.values()))
    patch, P = ref.backbone.patch_size, ref.backbone.num_prefix_tokens
    grid = ref.forecaster.grid
    snippets = snippet_index(world)
    rows: dict[str, list[torch.Tensor]] = {}
    loaders = [DataLoader(dataset, batch_size=batch_size, collate_fn=collate)]
    if logged is not None:
        loaders.append(DataLoader(logged, batch_size=batch_size, collate_fn=collate))
    for module in modules.values():
        module.eval()
    for batches in zip(*loaders, strict=True):
        batch = batches[0]
        if logged is not None and not (torch.equal(batch["context_frame_ids"], batches[1]["context_frame_ids"])
                                       and batch["city"] == batches[1]["city"]):
            raise ValueError("score_set: the logged set does not hold the same snippets in the same order")
        context = _encode(ref, batch["frames"])  # [B, T, N, C]
        target = _encode(ref, batch["target_frames"][:, -1:])[:, 0]  # [B, N, C]
        last = context[:, -1]
        flows = []
        for b in range(last.shape[0]):
            split, index = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
            offset = int(batch["annotated_frame_id"][b]) - S.ANNOTATED_INDEX  # frame number of plan index 0
            to_t, from_t = (int(batch[k][b, i]) - offset for k, i in (("target_frame_ids", -1),
                                                                        ("context_frame_ids", -1)))
            speed = None if ego_speed is None else ego_speed(split, index)
            flows.append(cell_flows(world, split, index, to_t, from_t, patch, speed)["warp_ego"])
        moved = warp(last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2), torch.cat(flows).to(last))
        tokens = {"oracle": target, "copy_last": last,
                  "warp_ego": torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)}
        for name, module in modules.items():
            tokens[name] = module.rollout_batch(batch, context, 1)[:, -1]
            if logged is not None and module.forecaster.conditioned:
                tokens[name + LOGGED] = module.rollout_batch({**batch, "actions": batches[1]["actions"]}, context,
                                                             1)[:, -1]
        layout = clip_windows(batch["frames"][:, :1], ref.window, ref.stride)[1]
        for name, t in tokens.items():
            pred = stitch_windows(ref.segmenter.semantic_logits(t, ref.window), layout).argmax(1)
            rows.setdefault(name, []).append(sample_confusions(pred, batch["label"]))
    return {name: torch.cat(c) for name, c in rows.items()}


def summarize(confusions: Mapping[str, torch.Tensor], comparisons: Sequence[tuple[str, str]],
              draws: int = 1000) -> dict:
    """mIoU / MO-mIoU of every row, the gap each closes (with its bootstrap interval), and the paired bootstrap
    of ``a - b`` for each comparison (a, b)."""
    rows = []
    for name, c in confusions.items():
        m = scores_from_confusion(c.sum(0), CLASS_NAMES, MOVING_CLASS_IDS)
        row = {"method": name, "miou": float(m["miou"]), "mo_miou": float(m["mo_miou"])}
        if name not in ("oracle", "copy_last"):
            row["gap_closed"] = {k: bootstrap_gap_closed(confusions, name, k, draws) for k in ("miou", "mo_miou")}
        rows.append(row)
    diffs = [{"a": a, "b": b, **{k: bootstrap_difference(confusions, a, b, k, draws) for k in ("miou", "mo_miou")}}
             for a, b in comparisons if a in confusions and b in confusions]
    return {"samples": int(next(iter(confusions.values())).shape[0]), "rows": rows, "differences": diffs}


def comparisons(modules: Mapping, observation_only: str | None, counterfactual: bool) -> list[tuple[str, str]]:
    """What decides the question for each conditioned model: vs observation-only, vs warp_ego, and on a
    counterfactual drive vs itself given the logged actions."""
    out = []
    for name, module in modules.items():
        if not module.forecaster.conditioned:
            continue
        if observation_only:
            out.append((name, observation_only))
        out.append((name, "warp_ego"))
        if counterfactual:
            out.append((name, name + LOGGED))
    return out


def candidate_flops(module, ks: Sequence[int] = (1, 2), steps: Sequence[int] = (1, 3)) -> dict:
    """GFLOPs (FlopCounterMode, one window) of encoding a frame, one forecast, one read-out, and of K candidate
    actions from one context (``forecast_candidates`` + K read-outs); the cost of each extra candidate."""
    fc, bb = module.forecaster, module.backbone
    if not fc.conditioned:
        raise ValueError("candidate_flops: an observation-only forecaster takes no candidate actions")
    with torch.enable_grad():  # FlopCounterMode's module tracker needs autograd on (views of the queries)
        return _candidate_flops(module, fc, bb, ks, steps)


def _candidate_flops(module, fc, bb, ks, steps) -> dict:
    H, W = module.window
    frame = torch.zeros(1, 3, H, W)
    context = bb.encode_context(torch.zeros(1, fc.num_context, 3, H, W))
    state = fc.init_stream()
    for t in range(fc.num_context):
        fc.stream_push(state, context[:, t])
    tokens = context[:, -1]
    out = {"encode_frame": flops_of(bb.encode, frame) / 1e9,
           "readout": flops_of(lambda: module.segmenter.semantic_logits(tokens, module.window)) / 1e9}
    for s in steps:
        one = flops_of(lambda s=s: fc.rollout(context, s, torch.zeros(1, s, 2))) / 1e9
        per_k = {}
        for k in ks:
            per_k[k] = flops_of(lambda k=k, s=s: fc.forecast_candidates(state, torch.zeros(1, k, s, 2))) / 1e9
            per_k[k] += k * out["readout"]
        k_max = max(ks)
        extra = (per_k[k_max] - per_k[min(ks)]) / max(1, k_max - min(ks))
        stream = out["encode_frame"] + one + out["readout"]  # what a streamed frame costs with one forecast
        out[f"t+{s}"] = {"forecast": one, "candidates": per_k, "extra_candidate": extra,
                         "full_forecast_streamed": stream,
                         "full_forecast_from_scratch": fc.num_context * out["encode_frame"] + one + out["readout"],
                         "extra_share_of_streamed": extra / stream}
    return out


def counterfactual_spec(world_root: str | Path) -> dict:
    path = Path(world_root) / COUNTERFACTUAL_DIR / COUNTERFACTUAL_MARKER
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: write the counterfactual set first (df3-synth "
                                f"root={world_root} counterfactual=true, or python -m df3.cli.actions)")
    return json.loads(path.read_text())


def measure(modules: Mapping, observation_only: str | None = "off", horizons: Sequence[str] = ("short", "mid"),
            alternatives: Sequence[str] | None = None, draws: int = 1000, batch_size: int = 8,
            flops: bool = True) -> dict:
    """Everything the module doc lists, for ``modules`` ({name: ForecastingModule} on one synthetic world)."""
    ref = next(iter(modules.values()))
    data = ref.cfg["data"]
    if data.get("source") != "synthetic":
        raise ValueError(f"the action measurement needs the synthetic world (its counterfactual drives and "
                         f"trajectories); this run has data.source={data.get('source')!r}")
    world = S.SyntheticCityConfig.from_dict(data["synthetic"])
    root = Path(data["root"])
    kwargs = dict(image_size=data["image_size"], num_context=data["num_context"], eval_stride=data["eval_stride"],
                  augment=False, actions=True)
    result = {"world": str(root), "logged": {}, "counterfactual": {}}
    for h in horizons:
        conf = score_set(modules, CityscapesSequences(root, data["val_split"], "eval", horizon=h, **kwargs), world,
                         batch_size=batch_size)
        result["logged"][h] = summarize(conf, comparisons(modules, observation_only, False), draws)
    if alternatives:
        spec = counterfactual_spec(root)
        for h in horizons:
            if h not in spec["divergence"]:
                continue
            d = spec["divergence"][h]
            logged = CityscapesSequences(S.counterfactual_root(root, h, "logged"), spec["split"], "eval",
                                         horizon=h, **kwargs)
            result["counterfactual"][h] = {}
            for alt in alternatives:
                def speed(split, index, alt=alt, d=d):
                    return S.alternative_speed(S.plan_of(world, split, index).ego_speed, alt, d, spec["decel"])
                ds = CityscapesSequences(S.counterfactual_root(root, h, alt), spec["split"], "eval", horizon=h,
                                         **kwargs)
                conf = score_set(modules, ds, world, speed, logged, batch_size)
                result["counterfactual"][h][alt] = summarize(conf, comparisons(modules, observation_only, True),
                                                             draws)
    if flops:
        conditioned = [n for n, m in modules.items() if m.forecaster.conditioned]
        if conditioned:
            result["flops"] = {n: candidate_flops(modules[n]) for n in conditioned}
    return result


# --------------------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------------------
def _interval(b: Mapping) -> str:
    return f"{b['value']:+.1f} [{b['low']:+.1f}, {b['high']:+.1f}]"


def _table(summary: Mapping) -> list[str]:
    lines = ["| row | mIoU | MO-mIoU | gap closed mIoU % | gap closed MO % |", "|---|---|---|---|---|"]
    for r in summary["rows"]:
        g = r.get("gap_closed")
        closed = ["–", "–"] if g is None else [f"{g[k]['value']:.0f} [{g[k]['low']:.0f}, {g[k]['high']:.0f}]"
                                              for k in ("miou", "mo_miou")]
        lines.append(f"| {r['method']} | {r['miou']:.1f} | {r['mo_miou']:.1f} | {closed[0]} | {closed[1]} |")
    if summary["differences"]:
        lines += ["", "| a - b | mIoU points [95 % bootstrap] | MO-mIoU points |", "|---|---|---|"]
        lines += [f"| {d['a']} - {d['b']} | {_interval(d['miou'])} | {_interval(d['mo_miou'])} |"
                  for d in summary["differences"]]
    return lines


def format_measurement(result: Mapping) -> str:
    out = []
    for h, summary in result["logged"].items():
        out += [f"### val set as logged, {h} horizon ({summary['samples']} samples)", "", *_table(summary), ""]
    for h, alts in result.get("counterfactual", {}).items():
        for alt, summary in alts.items():
            out += [f"### counterfactual drive `{alt}`, {h} horizon ({summary['samples']} samples; scored against the "
                    f"future rendered under `{alt}`; `{LOGGED[1:]}` rows: the same model given the logged actions)",
                    "", *_table(summary), ""]
    for name, f in result.get("flops", {}).items():
        out += [f"### GFLOPs of imagining candidate actions, {name} (one window, FlopCounterMode)", "",
                f"encode one frame {f['encode_frame']:.3f}, one read-out {f['readout']:.3f}", "",
                "| horizon | one forecast | full forecast (streamed frame) | each extra candidate | extra / full |",
                "|---|---|---|---|---|"]
        out += [f"| {k} | {v['forecast']:.3f} | {v['full_forecast_streamed']:.3f} | {v['extra_candidate']:.3f} | "
                f"{100 * v['extra_share_of_streamed']:.0f} % |" for k, v in f.items() if k.startswith("t+")]
        out.append("")
    return "\n".join(out)


def _plain_json(value):
    if isinstance(value, Mapping):
        return {str(k): _plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain_json(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_measurement(result: Mapping, out_dir: str | Path, header: str = "") -> Path:
    """actions.json and actions.md in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "actions.json").write_text(json.dumps(_plain_json(result), indent=2) + "\n")
    (out / "actions.md").write_text((header + "\n\n" if header else "") + format_measurement(result) + "\n")
    return out
