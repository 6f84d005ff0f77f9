"""Action-conditioned DF³, measured (docs/actions.md): does knowing what the ego will do pay?

``df3-actions`` trains stage 2 once per row of ``actions.runs`` on the embedded default (the paper's forecaster,
``off``, and the action-conditioned one, ``flow``) and calls ``measure`` here:

- on the world's own val set, at t+1 and t+3: oracle, copy-last, ``warp_ego`` (f_T moved by the flow of the
  commanded camera motion, which on logged data is the logged one: df3.eval.ceiling) and each model, in mIoU and
  MO-mIoU, with the share of the copy-last -> oracle gap closed and paired bootstrap intervals of the differences
  that decide the question (conditioned - observation-only, conditioned - warp_ego);
- on the counterfactual set (df3.data.synthetic.counterfactual: the same snippets driven as logged, braking to a
  stop, at twice the speed, after the context): every row scored against the future of each drive, the conditioned
  models given that drive's actions and, as a control, the logged ones (so it is the action, not the context,
  that moves the forecast), and ``warp_ego`` moved by that drive's camera motion;
- the GFLOPs of imagining one more candidate action against one full forecast (``forecast_candidates``; counted by
  df3.bench.measures.candidate_flops, which df3-bench reports with ``bench.action=flow``);
- a figure of one snippet's forecasts under the candidate drives beside the futures rendered under them
  (``candidate_figure``: ``candidate_samples`` -> df3.viz.candidate_actions_figure).

All rows of one set read out through one frozen stage-1 segmenter (the modules must share it and the backbone).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from df3.actions.forecaster import is_conditioned
from df3.bench import candidate_flops, candidate_table
from df3.data import synthetic
from df3.data.cityscapes import CLASS_NAMES, HORIZONS, MOVING_CLASS_IDS, CityscapesSequences
from df3.data.datamodule import collate
from df3.data.synthetic.counterfactual import COUNTERFACTUAL_DIR, COUNTERFACTUAL_MARKER
from df3.data.windows import clip_windows, stitch_windows
from df3.eval.ceiling import cell_flows, snippet_index
from df3.eval.metrics import (
    bootstrap_difference,
    bootstrap_gap_closed,
    sample_confusions,
    scores_from_confusion,
)
from df3.fusion.warp import warp
from df3.viz import candidate_actions_figure, to_image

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
        raise ValueError("the action measurement scores whole frames (one window, as df3.eval.ceiling)")
    return module.backbone.encode_context(windows)


@torch.no_grad()
def ego_flows(batch: dict, world, snippets: dict, patch: int, ego_speed=None) -> torch.Tensor:
    """The world's exact ego flow of each sample of an eval batch, from its last context frame to its last target
    frame, in cells [B, 2, h, w] (``df3.eval.ceiling.cell_flows``' ``warp_ego``).
    ``snippets``: ``snippet_index(world)``;
    ``ego_speed(split, index)``: the camera's per-frame speed of a counterfactual drive, None for the logged one."""
    flows = []
    for b in range(len(batch["city"])):
        split, index = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
        offset = int(batch["annotated_frame_id"][b]) - synthetic.ANNOTATED_INDEX  # frame number of plan index 0
        to_t, from_t = (int(batch[k][b, i]) - offset for k, i in (("target_frame_ids", -1), ("context_frame_ids", -1)))
        speed = None if ego_speed is None else ego_speed(split, index)
        flows.append(cell_flows(world, split, index, to_t, from_t, patch, speed)["warp_ego"])
    return torch.cat(flows)


def score_set(modules: Mapping, dataset: CityscapesSequences, world: synthetic.SyntheticCityConfig,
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
        flows = ego_flows(batch, world, snippets, patch, ego_speed)
        moved = warp(last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2), flows.to(last))
        tokens = {"oracle": target, "copy_last": last,
                  "warp_ego": torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)}
        for name, module in modules.items():
            tokens[name] = module.rollout_batch(batch, context, 1)[:, -1]
            if logged is not None and is_conditioned(module.forecaster):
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
        if not is_conditioned(module.forecaster):
            continue
        if observation_only:
            out.append((name, observation_only))
        out.append((name, "warp_ego"))
        if counterfactual:
            out.append((name, name + LOGGED))
    return out


def counterfactual_spec(world_root: str | Path) -> dict:
    path = Path(world_root) / COUNTERFACTUAL_DIR / COUNTERFACTUAL_MARKER
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: write the counterfactual set first (df3-synth "
                                f"root={world_root} counterfactual=true, or df3-actions)")
    return json.loads(path.read_text())


def measure(modules: Mapping, observation_only: str | None = "off", horizons: Sequence[str] = ("short", "mid"),
            alternatives: Sequence[str] | None = None, draws: int = 1000, batch_size: int = 8,
            flops: bool = True) -> dict:
    """Everything the module doc lists, for ``modules`` ({name: ForecastingModule} on one synthetic world)."""
    ref = next(iter(modules.values()))
    data = ref.run_config["data"]
    if data.get("source") != "synthetic":
        raise ValueError(f"the action measurement needs the synthetic world (its counterfactual drives and "
                         f"trajectories); this run has data.source={data.get('source')!r}")
    world = synthetic.SyntheticCityConfig.from_dict(data["synthetic"])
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
            logged = CityscapesSequences(synthetic.counterfactual_root(root, h, "logged"), spec["split"], "eval",
                                         horizon=h, **kwargs)
            result["counterfactual"][h] = {}
            for alt in alternatives:
                def speed(split, index, alt=alt, d=d):
                    return synthetic.alternative_speed(synthetic.plan_of(world, split, index).ego_speed, alt, d,
                                                       spec["decel"])
                ds = CityscapesSequences(synthetic.counterfactual_root(root, h, alt), spec["split"], "eval", horizon=h,
                                         **kwargs)
                conf = score_set(modules, ds, world, speed, logged, batch_size)
                result["counterfactual"][h][alt] = summarize(conf, comparisons(modules, observation_only, True),
                                                             draws)
    if flops:
        result["flops"] = {n: candidate_flops(m.backbone, m.forecaster, m.segmenter, m.window)
                           for n, m in modules.items() if is_conditioned(m.forecaster)}
    return result


# --------------------------------------------------------------------------------------------------------
# the candidate-actions figure
# --------------------------------------------------------------------------------------------------------
FIGURE_HORIZONS = (1, 3)  # forecast steps the figure shows, where the horizon's protocol reaches them


@torch.no_grad()
def candidate_samples(module, horizon: str = "mid", alternatives: Sequence[str] | None = None,
                      index: int = 0) -> tuple[np.ndarray, list[dict]]:
    """One val snippet of the counterfactual set, imagined under each of its drives (df3.viz.candidate_actions_figure
    draws what this returns): the last context frame (RGB), and per drive its label, the frames rendered at t+1 and
    t+3 under it, the true segmentation of the annotated frame and ``module``'s forecasts under the drive's actions.

    The drives share the context (their frames are the logged ones up to the divergence, df3.data.synthetic
    .counterfactual), so one context pass serves all K of them: ``rollout_candidates`` (``forecast_candidates`` on the
    context's stream). ``module``: an action-conditioned ForecastingModule on the synthetic world.
    """
    if not is_conditioned(module.forecaster):
        raise ValueError("candidate_samples: the paper's observation-only model (model=df3) takes no candidate actions")
    if module.segmenter is None:
        raise ValueError("candidate_samples: the model has no stage-1 segmenter (stage.segmenter_ckpt) to read out")

    data = module.run_config["data"]
    root = Path(data["root"])
    spec = counterfactual_spec(root)
    if horizon not in spec["divergence"]:
        raise ValueError(f"candidate_samples: horizon {horizon!r} is not in the counterfactual set at {root} "
                         f"(it holds {sorted(spec['divergence'])})")
    alternatives = list(spec["alternatives"] if alternatives is None else alternatives)
    unknown = [a for a in alternatives if a not in spec["alternatives"]]
    if not alternatives or unknown:
        raise ValueError(f"candidate_samples: alternatives {alternatives}; the counterfactual set at {root} holds "
                         f"{spec['alternatives']}")
    kwargs = dict(image_size=data["image_size"], num_context=data["num_context"], eval_stride=data["eval_stride"],
                  augment=False, actions=True)
    items = []
    for alt in alternatives:
        ds = CityscapesSequences(synthetic.counterfactual_root(root, horizon, alt), spec["split"], "eval",
                                 horizon=horizon, **kwargs)
        if not 0 <= index < len(ds):
            raise IndexError(f"candidate_samples: snippet {index}; the counterfactual set holds {len(ds)} val snippets")
        items.append(ds[index])
    if not all(torch.equal(it["frames"], items[0]["frames"]) for it in items):
        raise ValueError(f"candidate_samples: the drives {alternatives} of snippet {index} do not share their context "
                         "frames; the counterfactual set is not the one this world writes")
    T, steps = module.forecaster.num_context, HORIZONS[horizon]
    actions = torch.stack([it["actions"][T - 1:] for it in items])  # [K, steps, A]: the forecast steps' actions
    frames = items[0]["frames"][None]  # [1, T, 3, H, W]
    context = _encode(module, frames)  # [1, T, N, C]
    tokens = module.forecaster.rollout_candidates(context, actions[None].to(context))[0]  # [K, steps, N, C]
    layout = clip_windows(frames[:, :1], module.window, module.stride)[1]
    shown = [h for h in FIGURE_HORIZONS if h <= steps]
    mean, std = module.backbone.mean, module.backbone.std
    rows = []
    for k, (alt, item) in enumerate(zip(alternatives, items)):
        moves = " ".join(f"{d:.2f}" for d in actions[k, :, 0].tolist())
        rows.append({"label": f"{alt}: {moves} m/step",
                     "future": {h: to_image(item["target_frames"][h - 1], mean, std) for h in shown},
                     "truth": {steps: item["label"].numpy()} if item["has_label"] and steps in shown else {},
                     "forecast": {h: stitch_windows(module.segmenter.semantic_logits(tokens[k, h - 1][None],
                                                                                    module.window),
                                                    layout)[0].argmax(0).numpy() for h in shown}})
    return to_image(frames[0, -1], mean, std), rows


def candidate_figure(module, path: str | Path, horizon: str = "mid", alternatives: Sequence[str] | None = None,
                     index: int = 0) -> Path:
    """The candidate-actions figure of docs/actions.md for ``module`` (``candidate_samples``), written to ``path``."""
    context, rows = candidate_samples(module, horizon, alternatives, index)
    return candidate_actions_figure(context, rows, path)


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
    if result.get("flops"):
        costs = "; ".join(f"{n}: encode a frame {f['encode_frame']:.3f}, its context pass {f['context_pass']:.3f}, "
                          f"one read-out {f['readout']:.3f}" for n, f in result["flops"].items())
        out += ["### GFLOPs of imagining candidate actions (one window, FlopCounterMode on the meta device; "
                "df3.bench.measures.candidate_flops)", "", f"A new frame, the earlier T-1 in the stream ({costs}); K "
                "candidates from its one shared context: forecast_candidates + K read-outs.", "",
                *candidate_table(result["flops"]), ""]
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
