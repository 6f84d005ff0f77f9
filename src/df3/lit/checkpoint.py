"""A checkpoint is data, never code: reading df3 checkpoints and the run configs stored in them.

df3-eval, df3-predict, stage 2's ``stage.segmenter_ckpt`` and resuming (``ckpt_path``) read files that are not
the user's command line. ``torch.load(weights_only=True)`` keeps pickle out; this module keeps the stored config
from choosing what runs: before anything of it is built, the whole tree is walked and every ``_target_`` and
``stage.module`` must be one of the classes df3's own ``conf/`` names. Stored configs are saved resolved, so an
``${...}`` left in one was not written by df3 and is refused rather than resolved against this environment.
Where a stored config may write (a synthetic world at ``data.root``) is decided by the user alone: see
``load_forecasting`` below (df3-eval, df3-predict, the stream, the figures and the warp ceilings rebuild runs
with it).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch

VERSION_KEY = "df3_config_version"  # next to ``cfg`` in a checkpoint's hyper_parameters
CONFIG_VERSION = 3  # 1: before stored configs were checked (no key); 2: checked, carries the key;
# 3: stage.module is a node (the LightningModule's _target_, its optimiser and scheduler as partials: df3.lit.build)

# Everything df3's conf/ builds by ``_target_`` (tests/test_checkpoint_security.py keeps this in step with conf/).
ALLOWED_TARGETS = frozenset({
    "df3.backbone.FrozenViT",
    "df3.baselines.foresight.ForesightForecaster",
    "df3.data.datamodule.DF3DataModule",
    "df3.forecaster.DF3Forecaster",
    "df3.lit.callbacks.Float32MatmulPrecision",
    "df3.losses.FeatureLoss",
    "df3.segmenter.EoMTSegmenter",
    "df3.segmenter.MaskClassificationLoss",
    "df3.lit.common.warmup_cosine",
    "torch.optim.AdamW",
    "lightning.Trainer",
    "lightning.pytorch.callbacks.LearningRateMonitor",
    "lightning.pytorch.callbacks.ModelCheckpoint",
    "lightning.pytorch.callbacks.RichProgressBar",
    "lightning.pytorch.loggers.CSVLogger",
    "lightning.pytorch.loggers.TensorBoardLogger",
    "lightning.pytorch.loggers.WandbLogger",
})
ALLOWED_MODULES = frozenset({  # stage.module._target_: the LightningModule of each stage
    "df3.baselines.foresight_module.ForesightHeadModule",
    "df3.baselines.foresight_module.ForesightModule",
    "df3.lit.forecasting.ForecastingModule",
    "df3.lit.pretrain.PretrainModule",
    "df3.lit.segmentation.SegmentationModule",
})
# Keys that would let a stored config fetch and run code, or choose where downloads are written.
FORBIDDEN_KEYS = {
    "trust_remote_code": "runs Python code shipped with a model repository",
    "trust_repo": "runs Python code from a torch.hub repository",
    "cache_dir": "chooses where downloads are written",
}
LIGHTNING_SPECIAL_CKPT = ("last", "best", "hpc", "registry")  # ckpt_path values Lightning resolves itself


class UntrustedConfigError(ValueError):
    """A config stored in a checkpoint names code or a location df3 does not take from a file."""


def read_checkpoint(path: str | Path, what: str) -> dict:
    """The checkpoint dict, tensors and plain values only (``weights_only=True``: no pickled objects)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{what}={str(path)!r} does not exist")
    return torch.load(path, map_location="cpu", weights_only=True)


def check_stored_config(cfg: Mapping, source: str) -> None:
    """Refuse ``cfg`` (read from ``source``) unless every target in it is allowlisted; nothing is called here.

    Walks the whole tree, not just the nodes built today: Hydra instantiates nested ``_target_``s and keyword
    arguments too (``fusion=cfg["fusion"]`` would build a ``_target_`` inside it)."""
    stage = cfg.get("stage")
    module = stage.get("module") if isinstance(stage, Mapping) else None
    key = "stage.module"
    if isinstance(module, Mapping):  # version 3: a node
        module, key = module.get("_target_"), "stage.module._target_"
    if module is not None and module not in ALLOWED_MODULES:
        raise UntrustedConfigError(
            f"{source}: {key}={module!r} is not one of df3's stage modules {sorted(ALLOWED_MODULES)}; "
            "a checkpoint's config may only name df3's own classes. Nothing was built.")
    _walk(cfg, "", source)


def _walk(node, key: str, source: str) -> None:
    if isinstance(node, Mapping):
        for k, v in node.items():
            here = f"{key}.{k}" if key else str(k)
            if k == "_target_" and here != "stage.module._target_" and v not in ALLOWED_TARGETS:
                raise UntrustedConfigError(
                    f"{source}: {here}={v!r} is not one of the classes df3 builds from a stored config "
                    f"({', '.join(sorted(ALLOWED_TARGETS))}). A checkpoint is data: its config may only name "
                    "df3's own classes and the library classes df3's conf/ names. Nothing was built.")
            if k in FORBIDDEN_KEYS and v not in (None, False):
                raise UntrustedConfigError(
                    f"{source}: {here}={v!r} {FORBIDDEN_KEYS[k]}; a stored config may not set it (expected it "
                    "absent, null or false). Nothing was built.")
            _walk(v, here, source)
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            _walk(v, f"{key}[{i}]", source)
    elif isinstance(node, str) and "${" in node:
        raise UntrustedConfigError(
            f"{source}: {key}={node!r} is an interpolation. df3 stores configs resolved and does not resolve a "
            "file's interpolations against this environment (expected a plain value). Nothing was built.")


def stored_config(ckpt: Mapping, path: str | Path, what: str) -> dict:
    """The run config inside a df3 checkpoint, checked (``check_stored_config``) and of a version this df3 reads."""
    source = f"{what}={str(path)!r}"
    hparams = ckpt.get("hyper_parameters") or {}
    cfg = hparams.get("cfg")
    if not isinstance(cfg, Mapping):
        raise ValueError(f"{source} is not a df3 checkpoint (no hyper_parameters.cfg)")
    version = hparams.get(VERSION_KEY, 1)  # checkpoints written before the key existed are version 1
    if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= CONFIG_VERSION:
        raise ValueError(f"{source}: hyper_parameters.{VERSION_KEY}={version!r}, but this df3 reads stored configs "
                         f"of versions 1 to {CONFIG_VERSION}: it was written by a newer df3; upgrade df3 to read it")
    check_stored_config(cfg, source)
    return upgrade_stored_config(dict(cfg), version)


def upgrade_stored_config(cfg: dict, version: int) -> dict:
    """A stored config of an older version in this version's form (called after the checks: nothing in it is
    built here). Versions 1 and 2 name the stage's module by a string and keep its optimiser under
    ``stage.optim``; version 3 makes ``stage.module`` a node with the optimiser and scheduler as partials and the
    stage's flags that the module takes (the same values, so the same run)."""
    stage = cfg.get("stage")
    if version >= 3 or not isinstance(stage, Mapping) or not isinstance(stage.get("module"), str):
        return cfg
    import inspect

    import hydra

    from df3.lit.build import PARTS  # lazy: df3.lit.build imports the modules, which import this one

    stage = dict(stage)
    target, optim = stage.pop("module"), dict(stage.pop("optim", None) or {})
    takes = inspect.signature(hydra.utils.get_class(target).__init__).parameters  # allowlisted above
    node = {"_target_": target, **{k: v for k, v in stage.items() if k in takes and k not in PARTS}}
    node["optimizer"] = {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": optim.get("lr", 1e-3),
                         "weight_decay": optim.get("weight_decay", 0.05)}
    node["scheduler"] = {"_target_": "df3.lit.common.warmup_cosine", "_partial_": True,
                         "warmup": optim.get("warmup", 0.05)}
    return {**cfg, "stage": {**stage, "module": node}}


def load_run(path: str | Path, what: str) -> tuple[dict, dict]:
    """(checked run config, checkpoint dict) of a df3 checkpoint; ``what`` names the option it came from."""
    ckpt = read_checkpoint(path, what)
    return stored_config(ckpt, path, what), ckpt


def check_resume(path: str | Path | None) -> None:
    """A checkpoint to resume from (``ckpt_path``) passes the same checks, and the ModelCheckpoint state it
    restores names only files inside that callback's own ``dirpath``: Lightning deletes superseded checkpoints
    by those names (it keeps local deletes inside ``dirpath`` itself, not remote ones)."""
    if path is None or str(path) in LIGHTNING_SPECIAL_CKPT or "://" in str(path):
        return  # Lightning's own names for this run's checkpoints; a remote file is read weights_only
    _, ckpt = load_run(path, "ckpt_path")
    source = f"ckpt_path={str(path)!r}"
    for name, state in (ckpt.get("callbacks") or {}).items():
        if not (isinstance(state, Mapping) and "dirpath" in state and str(name).startswith("ModelCheckpoint")):
            continue
        dirpath = str(state["dirpath"] or "")
        named = {f"{k}": state.get(k) for k in ("best_model_path", "kth_best_model_path", "last_model_path")}
        named.update({f"best_k_models[{p!r}]": p for p in (state.get("best_k_models") or {})})
        for key, file in named.items():
            if file and not _inside(str(file), dirpath):
                raise UntrustedConfigError(
                    f"{source}: callbacks[{name!r}].{key}={file!r} is not inside that callback's dirpath "
                    f"{dirpath!r}; a resumed run only manages checkpoints in its own folder. Nothing was run.")


def _inside(file: str, folder: str) -> bool:
    if not folder:
        return False
    if "://" in file or "://" in folder:
        return file.startswith(folder.rstrip("/") + "/") and ".." not in file.split("/")
    # normalised: Lightning's own check compares un-normalised paths, so "<dirpath>/../x" would pass it
    return Path(os.path.abspath(folder)) in Path(os.path.abspath(file)).parents


HORIZON_SETS = {"short": ["eval_short"], "mid": ["eval_mid"], "both": ["eval_short", "eval_mid"]}


EVAL_MODEL_KEYS = ("context_attention",)  # model keys an evaluation may change: none of them shapes a parameter


def load_forecasting(checkpoint: str | Path, data_overrides: Mapping | None = None, horizon: str = "both",
                     model_overrides: Mapping | None = None):
    """A ``ForecastingModule`` rebuilt from its checkpoint (weights_only=True; the stored config passes
    allowlist above first). ``data_overrides`` and ``model_overrides`` (``EVAL_MODEL_KEYS`` only) are the user's
    own (command line).

    The file does not decide where anything is written: a synthetic world is generated only at a ``data.root``
    the user gave; at the stored one it must already exist (``data.generate=false``)."""
    from df3.lit.build import build_module  # lazy: df3.lit.build imports the modules, which import this one

    if horizon not in HORIZON_SETS:
        raise ValueError(f"horizon={horizon!r}; expected one of {sorted(HORIZON_SETS)}")
    run_cfg, ckpt = load_run(checkpoint, "checkpoint")
    if (run_cfg.get("stage") or {}).get("name") != "forecasting" or not isinstance(run_cfg.get("data"), Mapping):
        raise ValueError(f"checkpoint={str(checkpoint)!r} is not a df3 forecasting checkpoint")
    user = {k: v for k, v in dict(data_overrides or {}).items() if v is not None}
    run_cfg["data"] = {**run_cfg["data"], **user, "val_sets": HORIZON_SETS[horizon], "generate": "root" in user}
    model = {k: v for k, v in dict(model_overrides or {}).items() if v is not None}
    if set(model) - set(EVAL_MODEL_KEYS):
        raise ValueError(f"model.{sorted(set(model) - set(EVAL_MODEL_KEYS))[0]}: an evaluation may change only "
                         f"{['model.' + k for k in EVAL_MODEL_KEYS]} of a checkpoint's model (the others shape its "
                         "parameters)")
    run_cfg["model"] = {**run_cfg["model"], **model}
    module = build_module(run_cfg, from_checkpoint=True)
    module.load_state_dict(ckpt["state_dict"])
    return module, run_cfg


def checkpoint_file(path: str | Path) -> Path:
    """A forecasting checkpoint file, or ``forecaster.ckpt`` inside a checkpoint directory."""
    path = Path(path).expanduser()
    if path.is_dir():
        if (path / "forecaster.ckpt").is_file():
            return path / "forecaster.ckpt"
        raise FileNotFoundError(f"checkpoint_dir={str(path)!r} holds no forecaster.ckpt (the demo writes "
                                "outputs/demo/checkpoints/forecaster.ckpt; for a df3-train run pass "
                                "checkpoint=<run>/checkpoints/last.ckpt)")
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint={str(path)!r} does not exist")
    return path
