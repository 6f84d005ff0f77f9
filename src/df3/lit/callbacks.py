"""Lightning callbacks of df3's own (conf/callbacks/default.yaml)."""

from __future__ import annotations

import lightning as L
import torch

MATMUL_PRECISIONS = ("highest", "high", "medium")


class Float32MatmulPrecision(L.Callback):
    """``torch.set_float32_matmul_precision`` when the trainer runs on a CUDA device: ``high`` (the default here)
    lets float32 matmuls run on TF32 tensor cores (Ampere and newer), what a user of an A100/H100 expects;
    bf16-mixed autocast still leaves float32 matmuls (losses, the fusion's soft-argmax). ``highest`` = full
    float32. On any other accelerator it does nothing, so that CPU runs stay as they were."""

    def __init__(self, precision: str = "high"):
        if precision not in MATMUL_PRECISIONS:
            raise ValueError(f"callbacks.float32_matmul_precision.precision={precision!r}; expected one of "
                             f"{MATMUL_PRECISIONS}")
        self.precision = precision

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if trainer.strategy.root_device.type == "cuda":
            torch.set_float32_matmul_precision(self.precision)
