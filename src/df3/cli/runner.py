"""The training and evaluation runs behind df3-train, df3-eval and df3-demo (the CLIs only compose config)."""

from __future__ import annotations

import json
import logging
import traceback
from collections.abc import Mapping
from pathlib import Path

import hydra
import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from df3.lit.common import plain
from df3.results import rows_table, write_results

log = logging.getLogger("df3")


def build_datamodule(cfg: Mapping, backbone, **overrides):
    """The shared DataModule, normalising with the backbone's own pixel mean/std."""
    return hydra.utils.instantiate(cfg["data"], mean=list(backbone.mean), std=list(backbone.std), _convert_="all",
                                   **overrides)


def build_trainer(cfg: Mapping, with_callbacks: bool = True, **overrides) -> L.Trainer:
    loggers = [hydra.utils.instantiate(c) for c in (cfg.get("logger") or {}).values() if c]
    callbacks = [hydra.utils.instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c] if with_callbacks else []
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
    from df3.lit.checkpoint import check_resume

    cfg = plain(cfg)
    check_resume(cfg.get("ckpt_path"))  # a file: checked before anything is built or written
    L.seed_everything(cfg["seed"], workers=True)
    out = output_dir(cfg)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
    module = hydra.utils.get_class(cfg["stage"]["module"])(cfg)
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
            write_results(out, rows, cfg, extra={"stage": cfg["stage"]["name"]})
            log.info("validation rows (last epoch):\n%s", rows_table(rows))
    summary["rows"] = getattr(module, "rows", None)
    summary["module"] = module
    return summary


def _checkpoint_path(trainer: L.Trainer) -> str | None:
    cb = trainer.checkpoint_callback
    if cb is None:
        return None
    return cb.last_model_path or cb.best_model_path or None


def guarded(job, cfg: DictConfig):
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


HORIZON_SETS = {"short": ["eval_short"], "mid": ["eval_mid"], "both": ["eval_short", "eval_mid"]}


def load_forecasting(checkpoint: str | Path, data_overrides: Mapping | None = None, horizon: str = "both"):
    """A ``ForecastingModule`` rebuilt from its checkpoint (weights_only=True; the stored config passes
    ``df3.lit.checkpoint``'s allowlist first). ``data_overrides`` are the user's own (command line).

    The file does not decide where anything is written: a synthetic world is generated only at a ``data.root``
    the user gave; at the stored one it must already exist (``data.generate=false``)."""
    from df3.lit.checkpoint import load_run
    from df3.lit.forecasting import ForecastingModule

    if horizon not in HORIZON_SETS:
        raise ValueError(f"horizon={horizon!r}; expected one of {sorted(HORIZON_SETS)}")
    run_cfg, ckpt = load_run(checkpoint, "checkpoint")
    if (run_cfg.get("stage") or {}).get("name") != "forecasting" or not isinstance(run_cfg.get("data"), Mapping):
        raise ValueError(f"checkpoint={str(checkpoint)!r} is not a df3 forecasting checkpoint")
    user = {k: v for k, v in dict(data_overrides or {}).items() if v is not None}
    run_cfg["data"] = {**run_cfg["data"], **user, "val_sets": HORIZON_SETS[horizon], "generate": "root" in user}
    with torch.random.fork_rng(devices=[]):  # seeded as train() builds it: a random-init backbone (checkpoint
        torch.manual_seed(int(run_cfg.get("seed", 0)))  # null) is not in the file and must come back the same
        module = ForecastingModule(run_cfg, from_checkpoint=True)
    module.load_state_dict(ckpt["state_dict"])
    return module, run_cfg


def evaluate(cfg: DictConfig | Mapping) -> dict:
    """Score oracle / copy-last / DF³ for the requested horizons; write metrics.json and results.{json,md}."""
    cfg = plain(cfg)
    module, run_cfg = load_forecasting(cfg["checkpoint"], cfg.get("data"), cfg.get("horizon", "both"))
    if module.segmenter is None:
        raise ValueError(f"{cfg['checkpoint']} was trained without a stage-1 segmenter (stage.segmenter_ckpt): "
                         "it has no task queries to score mIoU with")
    dm = build_datamodule(run_cfg, module.backbone)
    trainer = build_trainer({**cfg, "logger": None}, with_callbacks=False)
    trainer.validate(module, datamodule=dm)
    out = Path(cfg["output_dir"])
    out.mkdir(parents=True, exist_ok=True)
    if trainer.is_global_zero:
        (out / "metrics.json").write_text(json.dumps({"checkpoint": str(cfg["checkpoint"]), "rows": module.rows},
                                                     indent=2))
        write_results(out, module.rows, run_cfg, extra={"checkpoint": str(cfg["checkpoint"])}, title="df3-eval")
        print(rows_table(module.rows))
    return {"rows": module.rows, "output_dir": str(out)}
