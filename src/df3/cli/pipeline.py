"""The demo pipeline: every stage is a df3-train run composed from the same configs a user would type."""

from __future__ import annotations

import json
import logging
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from hydra import compose
from omegaconf import DictConfig, OmegaConf

from df3.cli.runner import evaluate, train
from df3.results import gap_closed, rows_table, write_results

log = logging.getLogger("df3.demo")


def _stage(name: str, overrides: Sequence[str], out: Path) -> dict:
    overrides = [*overrides, f"paths.output_dir={out / name}"]
    log.info("stage %s: df3-train %s", name, " ".join(overrides))
    cfg = compose(config_name="train", overrides=overrides)
    return train(cfg)


def check_floors(rows: Sequence[Mapping], minutes: float, floors: Mapping) -> list[dict]:
    """The demo's floors, each with its measured value and whether it is met."""
    checks = [{"floor": f"finishes in under {floors['minutes']} min", "value": round(minutes, 2),
               "met": minutes < floors["minutes"]}]
    for metric in ("miou", "mo_miou"):
        g = gap_closed(rows, "short", metric)
        checks.append({"floor": f"short-term DF³ closes >= {floors['short_gap_closed_pct']}% of the copy-last→oracle "
                                f"gap in {metric}", "value": None if g is None else round(g, 1),
                       "met": g is not None and g >= floors["short_gap_closed_pct"]})
    if floors.get("mid_beats_copy_last"):
        by = {r["method"]: r for r in rows if r["horizon"] == "mid"}
        for metric in ("miou", "mo_miou"):
            d, c = by.get("df3", {}).get(metric), by.get("copy_last", {}).get(metric)
            checks.append({"floor": f"mid-term DF³ beats copy-last in {metric}",
                           "value": None if d is None else round(d - c, 2), "met": d is not None and d > c})
    return checks


def run_demo(cfg: DictConfig) -> dict:
    t0 = time.time()
    d = cfg.demo
    out = Path(d.output_dir).resolve()
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    common = list(d.overrides)
    configs = {}

    if d.pretrain:
        backbone_file = ckpt_dir / "backbone.safetensors"
        res = _stage("pretrain", [*d.pretrain_overrides, *common, f"stage.export={backbone_file}"], out)
        configs["pretrain"] = OmegaConf.to_container(res["module"].hparams["cfg"])
        common.append(f"backbone.checkpoint={backbone_file}")

    res = _stage("segmentation", [*d.segmentation, *common], out)
    shutil.copyfile(res["checkpoint"], ckpt_dir / "segmenter.ckpt")
    configs["segmentation"] = res["module"].cfg

    res = _stage("forecasting", [*d.forecasting, *common, f"stage.segmenter_ckpt={ckpt_dir / 'segmenter.ckpt'}"], out)
    shutil.copyfile(res["checkpoint"], ckpt_dir / "forecaster.ckpt")
    configs["forecasting"] = res["module"].cfg

    log.info("evaluating oracle / copy-last / DF³ at t+1 and t+3")
    ev_cfg = compose(config_name="eval", overrides=[f"checkpoint={ckpt_dir / 'forecaster.ckpt'}", "horizon=both",
                                                   f"output_dir={out / 'eval'}"])
    rows = evaluate(ev_cfg)["rows"]

    figures = _figures(out, ckpt_dir)
    minutes = (time.time() - t0) / 60
    checks = check_floors(rows, minutes, d.floors)
    write_results(out, rows, configs, efficiency=_efficiency(configs["forecasting"]),
                  extra={"floors": checks, "minutes": round(minutes, 2), "figures": figures},
                  title="df3 demo (embedded default: synthetic world, shipped small ViT)")
    lines = [rows_table(rows), "", f"finished in {minutes:.1f} min; results in {out}", "floors:"]
    lines += [f"  [{'ok' if c['met'] else 'MISSED'}] {c['floor']}: {c['value']}" for c in checks]
    text = "\n".join(lines)
    (out / "results.md").write_text((out / "results.md").read_text() + "\n## floors\n\n" + "\n".join(lines[-len(checks):])
                                    + "\n")
    print(text, flush=True)
    if d.strict and not all(c["met"] for c in checks):
        sys.exit(1)
    return {"rows": rows, "floors": checks}


def _efficiency(run_cfg: Mapping) -> dict:
    """GFLOPs and parameters of each row's method at the demo's size (counted on the meta device)."""
    try:
        from df3.bench import efficiency_for_config
    except ImportError:
        return {}
    try:
        return efficiency_for_config(run_cfg)
    except Exception as err:  # efficiency is a report, never a reason to lose the demo's results
        log.warning("efficiency count skipped: %s", err)
        return {"error": str(err)}


def _figures(out: Path, ckpt_dir: Path) -> list[str]:
    try:
        from df3.viz import demo_figures
    except ImportError:
        return []
    try:
        return [str(p) for p in demo_figures(ckpt_dir, out / "figures")]
    except Exception as err:
        log.warning("figures skipped: %s", err)
        return []


if __name__ == "__main__":
    print(json.dumps({"usage": "df3-demo [demo.pretrain=true] [demo.overrides=[...]]"}))
