"""Context fusion variants, one file each, one registry (``fusion=<name>`` in Hydra).

concat, attn, warp, xcorr, warp_xcorr (MACF, the paper's default). All map the terminal-block outputs of the
prediction queries back to L1 features: ``(q_patch, q_prefix, context) -> (patch, prefix)``.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping

from df3.fusion import attn, concat, warp, warp_xcorr, xcorr  # noqa: F401  (each registers its variant)
from df3.fusion.base import FUSIONS, ContextFusion, register_fusion
from df3.utils.cfg import plain

__all__ = ["FUSIONS", "ContextFusion", "build_fusion", "fusion_names", "register_fusion"]

DEFAULT_FUSION = {"name": "warp_xcorr"}


def fusion_names() -> list[str]:
    return sorted(FUSIONS)


BUILDER_KEYS = ("self", "dim", "grid", "num_prefix", "num_context")  # set by the forecaster, not config


def build_fusion(cfg: Mapping | None, dim: int, grid: tuple[int, int], num_prefix: int,
                 num_context: int = 4) -> ContextFusion:
    """Build a fusion from ``{"name": ..., **hyper-parameters}`` (a dict or a DictConfig; None = warp_xcorr)."""
    cfg = plain(DEFAULT_FUSION if cfg is None else cfg)
    name = cfg.pop("name", None)
    if name not in FUSIONS:
        raise ValueError(f"fusion.name={name!r} is not a fusion; expected one of {fusion_names()}")
    cls = FUSIONS[name]
    params = [p for p in inspect.signature(cls.__init__).parameters if p not in BUILDER_KEYS]
    unknown = sorted(set(cfg) - set(params))
    if unknown:
        raise ValueError(f"fusion={name}: unknown key(s) {unknown}; {name} takes {params}")
    return cls(dim, tuple(grid), num_prefix, num_context, **cfg)
