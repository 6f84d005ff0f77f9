"""The demo pipeline: every stage is a df3-train run composed from the same configs a user would type."""

from __future__ import annotations

import logging
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from hydra import compose
from omegaconf import DictConfig, OmegaConf

from df3.bench import run_bench
from df3.cli.runner import build_trainer, train
from df3.data.cityscapes import HORIZONS
from df3.data.synthetic import SyntheticCityConfig
from df3.data.windows import stitch_windows
from df3.eval.ceiling import dense_cell_ceilings, format_ceilings, warp_ceilings
from df3.eval.results import dense_section, gap_closed, rows_table, write_results
from df3.lit.build import load_forecasting
from df3.lit.checkpoint import checkpoint_file, load_run
from df3.lit.common import build_datamodule
from df3.lit.readout import stitched
from df3.viz import feature_pca, fig4, multitask_figure, to_image, training_curves

log = logging.getLogger("df3.demo")



def demo_figures(checkpoint_dir: str | Path, out_dir: str | Path, num_samples: int = 3) -> list[Path]:
    """fig4.png, feature_pca.png, training_curves.png and (with a depth and normal read-out) multitask.png for the
    demo's checkpoints.

    From ``checkpoint_dir/forecaster.ckpt``: the first ``num_samples`` short-term validation samples (t+1) of its
    own data; curves from the demo's run dirs ``checkpoint_dir.parent / {segmentation, forecasting}``.
    """
    checkpoint_dir, out_dir = Path(checkpoint_dir), Path(out_dir)
    overrides = {"num_workers": 0, "max_val_samples": num_samples, "val_batch_size": num_samples,
                 "score_at": "model"}  # the ground-truth panel at the maps' size
    module, run_cfg = load_forecasting(checkpoint_file(checkpoint_dir), data_overrides=overrides, horizon="short")
    if module.segmenter is None:
        raise ValueError(f"{checkpoint_dir}: the forecaster was trained without a stage-1 segmenter; fig4 needs one")
    module.eval()
    dm = build_datamodule(run_cfg, module.backbone)
    dm.prepare_data()
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()[0]))
    with torch.no_grad():
        context, layout = module.encode_clip(batch, "frames")  # [B*nw, T, N, C]
        target = module.encode_clip(batch, "target_frames")[0][:, -1]  # [B*nw, N, C]
        forecast = module.rollout_batch(batch, context, layout.num_windows)[:, -1]

        def segment(tokens):
            return stitch_windows(module.segmenter.semantic_logits(tokens, module.window), layout).argmax(1)

        maps = {"oracle": segment(target), "copy_last": segment(context[:, -1]), "df3": segment(forecast)}
        dense = {} if module.readout is None else stitched(module.readout(forecast), layout,
                                                           tuple(batch["label"].shape[-2:]))
    mean, std = module.backbone.mean, module.backbone.std
    samples = [{"context": to_image(batch["frames"][b, -1], mean, std), "ground_truth": batch["label"][b],
                **{k: v[b] for k, v in maps.items()}} for b in range(batch["frames"].shape[0])]
    paths = [fig4(samples, out_dir / "fig4.png")]
    if dense:  # the same forecast read as depth and normals, next to the truth of frame T+1
        for b, sample in enumerate(samples):
            sample.update({f"{task}_{k}": v[b] for task in dense for k, v in (("truth", batch[task]),
                                                                               ("df3", dense[task]))})
        paths.append(multitask_figure(samples, out_dir / "multitask.png", float(module.readout.bin_centres[-1])
                                      if "depth" in dense else 1.0))
    rows = min(3, target.shape[0])
    paths.append(feature_pca(target[:rows], forecast[:rows], module.forecaster.grid, out_dir / "feature_pca.png"))
    runs = [checkpoint_dir.parent / name for name in ("segmentation", "forecasting")]
    runs = [r for r in runs if (r / "csv" / "metrics.csv").is_file()]
    if runs:
        paths.append(training_curves(runs, out_dir / "training_curves.png"))
    return paths


def _stage(name: str, overrides: Sequence[str], out: Path) -> dict:
    overrides = [*overrides, f"paths.output_dir={out / name}"]
    log.info("stage %s: df3-train %s", name, " ".join(overrides))
    cfg = compose(config_name="train", overrides=overrides)
    return train(cfg)


def check_floors(rows: Sequence[Mapping], ceilings: Sequence[Mapping], minutes: float, floors: Mapping,
                 dense: Sequence[Mapping] = ()) -> list[dict]:
    """The demo's floors (headroom, DF³ learns the future, still fast), each with its value and whether
    it is met. rows: the demo's rows; ceilings: df3.eval.ceiling results (warp_true), one per horizon; dense: the
    depth and normal differences DF³ − copy-last with their bootstrap intervals (``PaperRows.compute_dense``)."""
    by = {(r["horizon"], r["method"]): r for r in rows}
    checks = [{"floor": f"finishes in under {floors['minutes']} min", "value": round(minutes, 2),
               "met": minutes < floors["minutes"]}]

    def add(text: str, value: float | None, ok) -> None:
        checks.append({"floor": text, "value": None if value is None else round(value, 1),
                       "met": value is not None and bool(ok(value))})

    for metric, name in (("miou", "mIoU"), ("mo_miou", "MO-mIoU")):
        oracle, copy = by.get(("short", "oracle"), {}).get(metric), by.get(("short", "copy_last"), {}).get(metric)
        low = floors["oracle"][metric]
        add(f"oracle >= {low} {name}", oracle, lambda v, low=low: v >= low)
        most = floors["copy_last_share_of_oracle"][metric]
        share = None if oracle is None or copy is None or oracle <= 0 else 100 * copy / oracle
        add(f"copy-last at t+1 keeps <= {most}% of the oracle's {name}", share, lambda v, most=most: v <= most)
    for c in ceilings:
        if c["horizon"] != "short":
            continue
        low = floors["warp_true_gap_closed"]
        scopes = [("", c["rows"])]
        if "seen" in c:  # the same on the pixels visible in f_T: what a warp can bring back (df3.eval.ceiling)
            scopes.append((", on the pixels visible in f_T", [{**r, **r["seen"]} for r in c["rows"]]))
        for scope, ceiling_rows in scopes:
            for metric, name in (("miou", "mIoU"), ("mo_miou", "MO-mIoU")):
                add(f"warp_true closes >= {low}% of the t+1 gap in {name}{scope}",
                    gap_closed(ceiling_rows, "short", metric, "warp_true"), lambda v, low=low: v >= low)
    for horizon, low in floors["df3_gap_closed"].items():
        for metric, name in (("miou", "mIoU"), ("mo_miou", "MO-mIoU")):
            add(f"DF³ closes >= {low}% of the t+{HORIZONS[horizon]} gap in {name}", gap_closed(rows, horizon, metric),
                lambda v, low=low: v >= low)
    depth = next((d for d in dense if d["task"] == "depth" and d["horizon"] == "short" and d["method"] == "df3"), None)
    for metric in floors.get("depth_beats_copy_last") or () if depth else ():
        b, lower_better = depth[metric], metric in ("abs_rel", "rmse")  # the interval's side nearest zero
        checks.append({"floor": f"depth: DF³ beats copy-last at t+1 in {metric}, the {b['level']:.0%} interval "
                                "excluding zero", "value": round(b["value"], 4), "interval": [b["low"], b["high"]],
                       "met": b["high"] < 0 if lower_better else b["low"] > 0})
    return checks


def score_on_world(checkpoint: str | Path, run_cfg: Mapping, seed: int, ceilings: bool = True) -> dict:
    """The demo's rows (and warp ceilings) of a forecasting checkpoint on the val split of another world: the run's
    synthetic world with generator seed ``seed``, written beside it (the same folder rule as data=synthetic)."""
    module, cfg = load_forecasting(checkpoint, {"synthetic": {"seed": int(seed)}},
                                   data_dir=Path(run_cfg["data"]["root"]).parent)
    dm = build_datamodule(cfg, module.backbone)
    dm.prepare_data()
    trainer = build_trainer({"trainer": {**cfg["trainer"], "enable_progress_bar": False}, "logger": None},
                            with_callbacks=False)
    trainer.validate(module, datamodule=dm, verbose=False)
    return {"seed": int(seed), "root": cfg["data"]["root"], "rows": module.rows, "dense": module.dense_differences,
            "readout_seconds": module.readout_seconds,
            "warp_ceilings": [warp_ceilings(module, h) for h in module.horizons] if ceilings else []}


def readout_ceilings(run_cfg: Mapping, patch: int) -> dict:
    """The oracle's depth and normals next to the best any per-cell read-out of the exact ones reaches on the run's
    world's val split (df3.eval.ceiling.dense_cell_ceilings: one value per ``patch``-px cell)."""
    world = SyntheticCityConfig.from_dict(run_cfg["data"]["synthetic"])
    return dense_cell_ceilings(world, "val", world.num_sequences["val"], patch)


def dense_lines(rows: Sequence[Mapping], cells: Mapping | None, seconds: float) -> list[str]:
    """The demo's printed depth and normal lines: the oracle against the per-cell ceiling, and what they cost."""
    lines = [f"depth and normal read-outs: {seconds:.1f} s of this run's wall time (reading the oracle, copy-last and "
             "DF³ rows out on both worlds, their metrics and intervals, and the per-cell ceiling)"]
    oracle = next((r for r in rows if r["method"] == "oracle" and r["horizon"] == "short"), {})
    if cells:
        d, n = cells["depth"], cells["normals"]
        lines.append(f"oracle vs the best per-cell read-out of the exact labels (python -m df3.cli.ceiling --labels): "
                     f"AbsRel {oracle.get('depth_abs_rel', float('nan')):.3f} vs {d['abs_rel']:.3f}, δ1 "
                     f"{oracle.get('depth_delta1', float('nan')):.1f} vs {d['delta1']:.1f} %; normals "
                     f"{oracle.get('normals_mean_angle', float('nan')):.1f} vs {n['mean_angle']:.1f}° mean angle")
    return lines


def run_demo(cfg: DictConfig) -> dict:
    t0 = time.time()
    d = cfg.demo
    if d.get("unseen_seed") is not None and int(d.unseen_seed) == int(cfg.data.synthetic.seed):
        raise ValueError(f"demo.unseen_seed={d.unseen_seed} is the demo's own world (data.synthetic.seed): choose "
                         "another seed, or demo.unseen_seed=null")
    out = Path(d.output_dir).resolve()
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    common = [*d.overrides, *_user_overrides()]
    configs = {}

    if d.pretrain:
        backbone_file = ckpt_dir / "backbone.safetensors"
        res = _stage("pretrain", [*d.pretrain_overrides, *common, f"stage.export={backbone_file}"], out)
        configs["pretrain"] = res["module"].run_config
        common.append(f"backbone.checkpoint={backbone_file}")

    def read_out(stage: str, file: str, key: str, what: str) -> str:
        """A read-out stage 2 takes frozen: the shipped checkpoint ``demo.<key>`` (made the documented way,
        docs/segmenter.md) copied in, or, when it is null or the demo pretrains its own backbone, trained here
        (``df3-train`` with the stage's ``demo.<stage>`` overrides). Returns how it came."""
        shipped = d.get(key)
        if shipped and not d.pretrain:
            log.info("stage %s: the shipped %s %s", stage, what, shipped)
            shutil.copyfile(shipped, ckpt_dir / file)
            configs[stage] = load_run(ckpt_dir / file, f"demo.{key}")[0]
            return f"shipped {what} {Path(shipped).name} (demo.{key}; null trains it here)"
        res = _stage(stage, [*d[stage], *common], out)
        shutil.copyfile(res["checkpoint"], ckpt_dir / file)
        configs[stage] = res["module"].run_config
        return f"{what} trained in this run"

    stage1 = read_out("segmentation", "segmenter.ckpt", "segmenter_ckpt", "stage-1 checkpoint")
    readout = []  # stage 2's overrides that read the forecast as depth and normals too
    if d.get("dense"):
        run_readout = read_out("readout", "readout.ckpt", "readout_ckpt", "read-out")
        tasks = ",".join(configs["readout"]["readout"]["tasks"])
        readout = [f"stage.readout_ckpt={ckpt_dir / 'readout.ckpt'}", f"data.targets=[{tasks}]"]

    res = _stage("forecasting", [*d.forecasting, *common, f"stage.segmenter_ckpt={ckpt_dir / 'segmenter.ckpt'}",
                                 *readout], out)
    shutil.copyfile(res["checkpoint"], ckpt_dir / "forecaster.ckpt")
    configs["forecasting"] = res["module"].run_config

    # stage 2 validates once, after its last epoch, on the val split at t+1 and t+3 with oracle, copy-last and
    # DF³ through the frozen stage-1 segmenter: those are the demo's rows (df3-eval on forecaster.ckpt gives
    # the same numbers, tests/test_pipeline.py checks it)
    rows = res["rows"]
    ceilings = []
    if d.get("ceilings") and configs["forecasting"]["data"].get("source") == "synthetic":
        ceilings = [warp_ceilings(res["module"], h) for h in res["module"].horizons]

    # the same checkpoint on the val split of a world no stage of this run trained on
    unseen = None
    if d.get("unseen_seed") is not None and configs["forecasting"]["data"].get("source") == "synthetic":
        unseen = score_on_world(ckpt_dir / "forecaster.ckpt", configs["forecasting"], d.unseen_seed,
                                ceilings=bool(d.get("ceilings")))

    dense, dense_md = res["module"].dense_differences, []
    if readout:
        start = time.time()
        cells = (readout_ceilings(configs["forecasting"], res["module"].backbone.patch_size)
                 if configs["forecasting"]["data"].get("source") == "synthetic" else None)
        seconds = res["module"].readout_seconds + (unseen or {}).get("readout_seconds", 0.0) + time.time() - start
        dense_md = dense_lines(rows, cells, seconds)

    efficiency = _efficiency(configs["forecasting"])
    figures = [str(p) for p in demo_figures(ckpt_dir, out / "figures")]
    minutes = (time.time() - t0) / 60
    checks = check_floors(rows, ceilings, minutes, d.floors, dense)
    run = {"minutes": round(minutes, 2), "torch_threads": torch.get_num_threads(),
           "extensions": _extensions(configs["forecasting"]), "stage1": stage1}
    if readout:
        run.update(readout=run_readout, readout_seconds=round(seconds, 2), readout_cell_ceilings=cells)
    write_results(out, rows, configs, efficiency=efficiency,
                  extra={"floors": checks, **run, "figures": figures, "warp_ceilings": ceilings,
                         "unseen_world": unseen},
                  title="df3 demo (embedded default: synthetic world, shipped small ViT)", dense=dense)
    unseen_md = [] if unseen is None else [
        f"## on a world it never saw: the val split of world {unseen['seed']} (demo.unseen_seed)", "",
        rows_table(unseen["rows"]), "", *([dense_section(unseen["dense"])] if unseen.get("dense") else []),
        *(format_ceilings(c) + "\n" for c in unseen["warp_ceilings"])]
    floors = [f"  [{'ok' if c['met'] else 'MISSED'}] {c['floor']}: {c['value']}" for c in checks]
    with open(out / "results.md", "a") as f:
        if dense_md:
            f.write("\n" + "\n\n".join(dense_md) + "\n")
        f.write("\n## floors\n\n" + "\n".join(floors) + "\n")
        if ceilings:
            f.write("\n## headroom: warping f_T by the world's true motion (python -m df3.cli.ceiling)\n\n"
                    + "\n\n".join(format_ceilings(c) for c in ceilings) + "\n")
        if unseen_md:
            f.write("\n" + "\n".join(unseen_md))
    print("\n".join([rows_table(rows), "", *([dense_section(dense)] if dense else []), *dense_md,
                      f"segmenter: {stage1}", *([f"depth and normals: {run_readout}"] if readout else []),
                      f"DF³ as trained here: {run['extensions']}",
                      f"finished in {minutes:.1f} min wall time, {run['torch_threads']} torch threads; "
                      f"results in {out}",
                      "floors:", *floors,
                      *(["", *(format_ceilings(c) for c in ceilings)] if ceilings else []),
                      *(["", *unseen_md] if unseen_md else [])]), flush=True)
    if d.strict and not all(c["met"] for c in checks):
        sys.exit(1)
    return {"rows": rows, "floors": checks, "unseen_world": unseen}


def _user_overrides() -> list[str]:
    """The df3-train overrides typed on df3-demo's command line (everything but demo.* and hydra.*): they go to
    every stage, after the stage's own, as they would to df3-train."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():  # run_demo called from Python
        return []
    own = ("demo.", "hydra.", "hydra/")
    return [o for o in HydraConfig.get().overrides.task if not o.lstrip("+~").startswith(own)]


def _extensions(run_cfg: Mapping) -> str:
    """What the demo's DF³ is: the paper's fusion and radii, and any df3 extension its training used."""
    fusion, loss = run_cfg["fusion"], run_cfg["loss"]
    parts = [f"fusion {fusion['name']} radii {fusion.get('radii')}"]
    if loss.get("supervise") == "rollout":
        parts.append(f"df3 extension: {run_cfg['data']['num_targets']}-step rollout supervision "
                     "(loss.supervise=rollout)")
    elif loss.get("supervise") == "last":
        parts.append("supervised on frame T+1 only (loss.supervise=last; the paper: every context step, =all)")
    if loss.get("lambda_nce") != 0.5:
        parts.append(f"loss.lambda_nce={loss.get('lambda_nce')} (the paper's weight is 0.5; df3's InfoNCE reading)")
    if loss.get("lambda_task"):
        parts.append(f"df3 extension: task distillation (loss.lambda_task={loss['lambda_task']})")
    if fusion.get("flow_from_xcorr"):
        parts.append("df3 extension: fusion.flow_from_xcorr")
    if run_cfg.get("model", {}).get("rollout_warp", "chain") != "chain":
        parts.append(f"df3 extension: model.rollout_warp={run_cfg['model']['rollout_warp']}")
    return "; ".join(parts)


def _efficiency(run_cfg: Mapping) -> dict:
    """GFLOPs and parameters per forecast of each row's method at the demo's size (df3-bench, meta device)."""
    cfg = compose(config_name="bench", overrides=["bench=small", "bench.measure=[flops,params]",
                                                  "bench.only=[df3_warp_xcorr,df3_streaming,copy_last,foresight]"])
    bench = OmegaConf.to_container(cfg.bench, resolve=True)
    bench.update(backbone={k: run_cfg["backbone"][k] for k in ("source", "name", "context_layer", "model_kwargs")}
                 | {"checkpoint": None}, image_size=list(run_cfg["data"]["image_size"]),
                 window=list(run_cfg.get("window", {}).get("size") or run_cfg["data"]["image_size"]),
                 segmenter={"num_queries": run_cfg["segmenter"]["num_queries"]})
    bench["fusions"]["warp_xcorr"] = dict(run_cfg["fusion"])
    report = run_bench(bench, None, echo=False)
    keep = ("gflops", "params_total", "params_trainable")
    rows = {"df3_warp_xcorr": "df3", "df3_streaming": "df3_streaming", "copy_last": "copy_last",
            "foresight": "foresight"}
    return {row: {k: report["methods"][m][k] for k in keep} for m, row in rows.items()} | {
        "note": "df3-bench bench=small measure=[flops,params] at the demo's backbone, image and query count"}
