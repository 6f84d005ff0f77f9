"""Where and in which precision df3 runs: the device a config names (``auto``: CUDA if there is one) and the
autocast dtype (the streaming forecaster, df3-predict, df3-bench)."""

from __future__ import annotations

import torch

# autocast dtype by config name; None = no autocast (float32)
DTYPES: dict[str, torch.dtype | None] = {
    "float32": None, "fp32": None, "32": None,
    "bfloat16": torch.bfloat16, "bf16": torch.bfloat16,
    "float16": torch.float16, "fp16": torch.float16, "16": torch.float16,
}  # fmt: skip


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``auto`` = the first CUDA device if there is one, else the CPU."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={str(device)!r}, but torch sees no CUDA device; use device=cpu (or auto)")
    return device


def resolve_dtype(dtype: str | torch.dtype | None) -> torch.dtype | None:
    """The autocast dtype, or None for plain float32."""
    if dtype is None or isinstance(dtype, torch.dtype):
        return None if dtype in (None, torch.float32) else dtype
    key = str(dtype).removeprefix("torch.")
    if key not in DTYPES:
        raise ValueError(f"dtype={dtype!r}; expected one of {sorted(DTYPES)}")
    return DTYPES[key]
