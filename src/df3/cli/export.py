"""df3-export checkpoint_dir=<dir> format=onnx: the streaming step as an artifact that runs without torch.

Writes ``forecaster.onnx`` beside the checkpoint (or ``output=``): one graph from an 8-bit frame and the stream's
state to the class maps, logits and forecast L1 tokens at t and every horizon, and the new state
(df3.deploy.export.StreamStep); ``df3.deploy.onnx_runner.OnnxStream`` and ``df3-predict runtime=onnx`` run it.
With ``verify=true`` it then streams random frames through the file and through torch and prints how close they are.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from df3.config import conf_dir
from df3.deploy.export import export_checkpoint
from df3.utils.cfg import plain

log = logging.getLogger("df3.export")


def run(cfg: DictConfig | dict) -> dict:
    """Export ``cfg``'s checkpoint; return the artifact's metadata (and the verification, with ``verify``)."""
    cfg = plain(cfg)
    checkpoint = cfg.get("checkpoint") or cfg.get("checkpoint_dir")
    if not checkpoint:
        raise ValueError("df3-export: give checkpoint_dir=<dir with forecaster.ckpt> or checkpoint=<.ckpt>")
    meta = export_checkpoint(checkpoint, cfg.get("output"), fmt=cfg.get("format", "onnx"),
                             horizons=cfg.get("horizons", (1, 3)), exporter=cfg.get("exporter", "torchscript"),
                             verify_frames=cfg.get("verify_frames", 8) if cfg.get("verify", True) else 0)
    state = ", ".join(f"{k} {v}" for k, v in meta["state"].items())
    log.info("wrote %s (opset %d, %s exporter); state: %s", meta["path"], meta["opset"], meta["exporter"], state)
    if "verify" in meta:
        v = meta["verify"]
        log.info("verified over %d frames: logits %.2e relative (worst frame), class maps %.4f %% equal",
                 v["frames"], v["logits_rel_max"], 100 * v["labels_equal_min"])
    return meta


@hydra.main(config_path=conf_dir(), config_name="export", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
