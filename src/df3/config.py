"""Where df3's configs and shipped assets live, and the OmegaConf resolvers its YAML files use."""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

PACKAGE_DIR = Path(__file__).resolve().parent
ASSETS_DIR = PACKAGE_DIR / "assets"
REPO_DIR = PACKAGE_DIR.parents[1]
CONF_DIR = REPO_DIR / "conf"


def asset_path(name: str) -> str:
    """Absolute path of a file shipped in ``src/df3/assets`` (``${df3_asset:file}`` in YAML)."""
    return str(ASSETS_DIR / name)


def register_resolvers() -> None:
    if not OmegaConf.has_resolver("df3_asset"):
        OmegaConf.register_new_resolver("df3_asset", asset_path)


def conf_dir() -> str:
    if not CONF_DIR.is_dir():
        raise FileNotFoundError(f"df3's Hydra configs were expected at {CONF_DIR}; install df3 from a clone "
                                "of the repository with `make install` (pip install -e .)")
    return str(CONF_DIR)


register_resolvers()
