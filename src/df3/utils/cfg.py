"""A config as plain python: what a checkpoint stores and what the library's functions take."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf


def plain(cfg) -> dict:
    """A resolved, plain-python copy of a config (what a checkpoint stores): a DictConfig resolved, a mapping copied."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)
