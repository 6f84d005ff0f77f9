"""The console a run prints reads as a short report: one handler per line, no vendor tips."""

from __future__ import annotations

import logging
import logging.config

from hydra import compose, initialize_config_dir
from lightning.pytorch.utilities import rank_zero_info
from omegaconf import OmegaConf

import df3.cli.runner  # noqa: F401  (installs the filter of Lightning's tip, as every df3 command does)
from df3.config import CONF_DIR


def test_lightning_lines_print_once_and_its_tip_not_at_all(capsys):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        overrides = ["hydra.job.name=test", "hydra.runtime.output_dir=."]
        cfg = compose("train", return_hydra_config=True, overrides=overrides)
    job_logging = OmegaConf.to_container(cfg.hydra.job_logging, resolve=False)
    job_logging["handlers"].pop("file", None)  # the console alone
    job_logging["root"]["handlers"] = ["console"]
    names = ["", "lightning", "lightning.pytorch", "lightning.fabric", "timm"]
    saved = {n: (logging.getLogger(n).handlers[:], logging.getLogger(n).propagate, logging.getLogger(n).level)
             for n in names}
    try:
        logging.config.dictConfig(job_logging)
        rank_zero_info("GPU available: False, used: False")
        rank_zero_info("💡 Tip: For seamless cloud logging, try installing a cloud logger")
        logging.getLogger("timm.models._builder").info("Loading pretrained weights from file (x)")
        logging.getLogger("df3.demo").info("stage forecasting: df3-train ...")
        reached = {n: handlers_reached(n) for n in ("lightning.pytorch.utilities.rank_zero",
                                                     "lightning.fabric.utilities.seed", "df3.demo")}
    finally:
        for n, (handlers, propagate, level) in saved.items():
            logger = logging.getLogger(n)
            logger.handlers[:], logger.propagate = handlers, propagate
            logger.setLevel(level)
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["GPU available: False, used: False", "stage forecasting: df3-train ..."]
    assert all(len(h) == 1 for h in reached.values()), reached  # Lightning's own handlers are off


def handlers_reached(name: str) -> list[logging.Handler]:
    """The handlers a record logged at ``name`` reaches (the logger, then its parents while they propagate)."""
    logger, out = logging.getLogger(name), []
    while logger is not None:
        out += logger.handlers
        logger = logger.parent if logger.propagate else None
    return out
