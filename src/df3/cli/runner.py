"""The training and evaluation runs behind df3-train, df3-eval and df3-demo (the CLIs only compose config).

``build_datamodule`` and ``load_forecasting`` live in ``df3.lit``; they are imported here for the entry points."""

from __future__ import annotations

import json
import logging
import traceback
import warnings
from collections.abc import Mapping
from pathlib import Path

import hydra
import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from df3.eval.results import feature_section, is_scored, rows_table, write_results
from df3.lit.build import build_module, load_forecasting
from df3.lit.checkpoint import check_resume
from df3.lit.common import build_datamodule
from df3.utils.cfg import plain

log = logging.getLogger("df3")


class DropVendorTips(logging.Filter):
    """Lightning logs a tip to install a cloud logger with every Trainer it builds; df3's console leaves it out."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("💡 Tip")


logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(DropVendorTips())
# Lightning's warnings that say nothing about a df3 run: the frozen backbone and stage 1 are in eval mode on purpose,
# the demo's epochs are shorter than the logging interval, and a deprecation inside Lightning's own code.
for message in (r"Found \d+ module\(s\) in eval mode", r"The number of training batches .* is smaller than the logging",
                r"`isinstance\(treespec, LeafSpec\)` is deprecated"):
    warnings.filterwarnings("ignore", message=message)


def build_trainer(cfg: Mapping, with_callbacks: bool = True, **overrides) -> L.Trainer:
    loggers = [hydra.utils.instantiate(c) for c in (cfg.get("logger") or {}).values() if c]
    callbacks = ([hydra.utils.instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c]
                 if with_callbacks else [])
    if not loggers:
        callbacks = [c for c in callbacks if type(c).__name__ != "LearningRateMonitor"]
    if not cfg["trainer"].get("enable_progress_bar", True):  # e.g. trainer=debug: no bar, so no bar callback
        callbacks = [c for c in callbacks if not isinstance(c, L.pytorch.callbacks.ProgressBar)]
    return hydra.utils.instantiate(cfg["trainer"], logger=loggers or False, callbacks=callbacks, **overrides)


def output_dir(cfg: Mapping) -> Path:
    out = Path(cfg["paths"]["output_dir"])
    out.mkdir(parents=True, exist_ok=True)
    return out


def train(cfg: DictConfig | Mapping) -> dict:
    """Fit one stage; write metrics.json (and results.json/md for forecasting) into the run directory."""
    cfg = plain(cfg)
    check_resume(cfg.get("ckpt_path"))  # a file: checked before anything is built or written
    L.seed_everything(cfg["seed"], workers=True)
    out = output_dir(cfg)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
    module = build_module(cfg)
    dm = build_datamodule(cfg, getattr(module, "backbone", module))  # pretraining has no frozen backbone
    trainer = build_trainer(cfg)
    trainer.fit(module, datamodule=dm, ckpt_path=cfg.get("ckpt_path"), weights_only=True)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.is_tensor(v) and v.numel() == 1}
    summary = {"stage": cfg["stage"]["name"], "global_step": trainer.global_step, "metrics": metrics,
               "checkpoint": _checkpoint_path(trainer)}
    if trainer.is_global_zero:
        (out / "metrics.json").write_text(json.dumps(summary, indent=2))
        rows = getattr(module, "rows", None)
        if rows:
            write_results(out, rows, cfg, extra={"stage": cfg["stage"]["name"]},
                          dense=getattr(module, "dense_differences", None))
            log.info("validation rows (last epoch):\n%s", rows_table(rows))
    summary["rows"] = getattr(module, "rows", None)
    summary["module"] = module
    return summary


def _checkpoint_path(trainer: L.Trainer) -> str | None:
    cb = trainer.checkpoint_callback
    if cb is None:
        return None
    return cb.last_model_path or cb.best_model_path or None


def run_recording_failures(job, cfg: DictConfig):
    """Run a job; inside a Hydra multirun, a failure is written to error.txt and the sweep goes on."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        return job(cfg)
    except Exception:
        try:
            multirun = HydraConfig.get().mode == RunMode.MULTIRUN
        except ValueError:
            multirun = False
        if not multirun:
            raise
        out = Path(HydraConfig.get().runtime.output_dir)
        (out / "error.txt").write_text(traceback.format_exc())
        log.error("job %s failed (kept going; traceback in %s)", HydraConfig.get().job.num, out / "error.txt")
        return None


def evaluate(cfg: DictConfig | Mapping) -> dict:
    """Score oracle / copy-last / DF³ for the requested horizons; write metrics.json and results.{json,md}.

    mIoU needs the checkpoint's stage-1 segmenter and labelled samples; the feature-level rows (cosine and loss
    terms, DF³ − copy-last with its paired bootstrap interval) are scored with neither (e.g. data.source=video)."""
    cfg = plain(cfg)
    module, run_cfg = load_forecasting(cfg["checkpoint"], cfg.get("data"), cfg.get("horizon", "both"),
                                       cfg.get("model"), data_dir=cfg["paths"]["data_dir"],
                                       readout=cfg.get("readout_ckpt"))
    if module.segmenter is None:
        log.info("%s has no stage-1 segmenter (stage.segmenter_ckpt): feature-level rows only", cfg["checkpoint"])
    dm = build_datamodule(run_cfg, module.backbone)
    trainer = build_trainer({**cfg, "logger": None}, with_callbacks=False)
    trainer.validate(module, datamodule=dm)
    out = Path(cfg["output_dir"])
    out.mkdir(parents=True, exist_ok=True)
    if trainer.is_global_zero:
        (out / "metrics.json").write_text(json.dumps({"checkpoint": str(cfg["checkpoint"]), "rows": module.rows},
                                                     indent=2))
        write_results(out, module.rows, run_cfg, extra={"checkpoint": str(cfg["checkpoint"])}, title="df3-eval",
                      features=module.features, dense=getattr(module, "dense_differences", None))
        printed = [rows_table(module.rows)] if is_scored(module.rows) else []
        print("\n\n".join([*printed, *([feature_section(module.features).rstrip()] if module.features else [])]))
    return {"rows": module.rows, "features": module.features, "output_dir": str(out)}
