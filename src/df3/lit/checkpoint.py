"""A checkpoint is data, never code: reading df3 checkpoints and the run configs stored in them.

df3-eval, df3-predict, stage 2's ``stage.segmenter_ckpt`` and ``stage.init_from`` and resuming (``ckpt_path``) read
files that are not the user's command line. ``torch.load(weights_only=True)`` keeps pickle out; this module keeps the
stored config from choosing what runs: before anything of it is built, the whole tree is walked and every
``_target_`` and ``stage.module`` must be one of the classes df3's own ``conf/`` names. Stored configs are saved
resolved, so an ``${...}`` left in one was not written by df3 and is refused rather than resolved against this
environment. Where a stored config may write (a synthetic world at ``data.root``) is decided by the user alone: see
``load_forecasting`` below (df3-eval, df3-predict, the stream, the figures and the warp ceilings rebuild runs
with it).
"""

from __future__ import annotations

import filecmp
import inspect
import os
from collections.abc import Mapping
from pathlib import Path

import hydra
import torch

VERSION_KEY = "df3_config_version"  # next to ``cfg`` in a checkpoint's hyper_parameters
CONFIG_VERSION = 4  # 1: before stored configs were checked (no key); 2: checked, carries the key;
# 3: stage.module is a node (the LightningModule's _target_, its optimiser and scheduler as partials: df3.lit.build);
# 4: the package's layout by purpose (lit/, eval/, deploy/, actions/), the action extension its own model class

# Everything df3's conf/ builds by ``_target_`` (tests/test_checkpoint_security.py keeps this in step with conf/).
ALLOWED_TARGETS = frozenset({
    "df3.backbone.FrozenViT",
    "df3.baselines.foresight.ForesightForecaster",
    "df3.data.datamodule.DF3DataModule",
    "df3.dense_readout.DenseReadout",
    "df3.forecaster.DF3Forecaster",
    "df3.actions.forecaster.ActionConditionedForecaster",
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
    "df3.lit.foresight.ForesightHeadModule",
    "df3.lit.foresight.ForesightModule",
    "df3.lit.forecasting.ForecastingModule",
    "df3.lit.pretrain.PretrainModule",
    "df3.lit.readout.ReadoutModule",
    "df3.lit.segmentation.SegmentationModule",
})
# Version 4 moved classes: the only bridge from the paths older checkpoints store to today's (upgrade_stored_config).
MOVED_TARGETS = {
    "df3.baselines.foresight_module.ForesightHeadModule": "df3.lit.foresight.ForesightHeadModule",
    "df3.baselines.foresight_module.ForesightModule": "df3.lit.foresight.ForesightModule",
}
# ... and state-dict keys: version 3's model.action=flow kept its ego-flow field inside the fusion
MOVED_KEYS = {"forecaster.fusion.action.field": "forecaster.ego_flow.field"}
ACTION_PLACEMENTS_V3 = {"flow": "df3.actions.forecaster.ActionConditionedForecaster"}  # v3's model.action -> class
# Keys that would let a stored config fetch and run code, or choose where downloads are written.
FORBIDDEN_KEYS = {
    "trust_remote_code": "runs Python code shipped with a model repository",
    "trust_repo": "runs Python code from a torch.hub repository",
    "cache_dir": "chooses where downloads are written",
}
# The constructor arguments df3.lit.build hands a stage module built (its PARTS; tests/test_build.py keeps the two
# in step): an old stored stage's keys of these names are not the module node's.
PART_NAMES = frozenset({"config", "backbone", "window", "stride", "forecaster", "head_checkpoint", "predictor",
                        "frozen_head", "frozen_dense_heads", "feature_layers", "pca", "segmenter", "frozen_segmenter",
                        "readout", "frozen_readout", "vit", "loss", "val_sets", "train_mode", "num_targets",
                        "actions"})
LIGHTNING_SPECIAL_CKPT = ("last", "best", "hpc", "registry")  # ckpt_path values Lightning resolves itself


class UntrustedConfigError(ValueError):
    """A config stored in a checkpoint names code or a location df3 does not take from a file."""


def read_checkpoint(path: str | Path, what: str) -> dict:
    """The checkpoint dict, tensors and plain values only (``weights_only=True``: no pickled objects)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{what}={str(path)!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # not a torch file, or one holding pickled objects that weights_only refuses
        raise ValueError(f"{what}={str(path)!r} is not a df3 checkpoint: torch.load(weights_only=True) cannot read it "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    if not isinstance(ckpt, Mapping):
        raise ValueError(f"{what}={str(path)!r} holds a {type(ckpt).__name__}, not a df3 checkpoint (expected the "
                         "dict a Lightning Trainer saves)")
    return ckpt


def check_stored_config(cfg: Mapping, source: str, version: int = CONFIG_VERSION) -> None:
    """Refuse ``cfg`` (read from ``source``) unless every target in it is allowlisted; nothing is called here.

    Walks the whole tree, not just the nodes built today: Hydra instantiates nested ``_target_``s and keyword
    arguments too (``fusion=cfg["fusion"]`` would build a ``_target_`` inside it). A config older than version 4 may
    name a class by its path before the move (``MOVED_TARGETS``); ``upgrade_stored_config`` renames it."""
    stage = cfg.get("stage")
    module = stage.get("module") if isinstance(stage, Mapping) else None
    key = "stage.module"
    if isinstance(module, Mapping):  # version 3: a node
        module, key = module.get("_target_"), "stage.module._target_"
    if module is not None and module not in ALLOWED_MODULES and not (version < 4 and module in MOVED_TARGETS):
        raise UntrustedConfigError(
            f"{source}: {key}={module!r} is not one of df3's stage modules {sorted(ALLOWED_MODULES)}; "
            "a checkpoint's config may only name df3's own classes. Nothing was built.")
    _walk(cfg, "", source, ALLOWED_TARGETS | (MOVED_TARGETS.keys() if version < 4 else set()))


def _walk(node, key: str, source: str, allowed) -> None:
    if isinstance(node, Mapping):
        for k, v in node.items():
            here = f"{key}.{k}" if key else str(k)
            if k == "_target_" and here != "stage.module._target_" and v not in allowed:
                raise UntrustedConfigError(
                    f"{source}: {here}={v!r} is not one of the classes df3 builds from a stored config "
                    f"({', '.join(sorted(ALLOWED_TARGETS))}). A checkpoint is data: its config may only name "
                    "df3's own classes and the library classes df3's conf/ names. Nothing was built.")
            if k in FORBIDDEN_KEYS and v not in (None, False):
                raise UntrustedConfigError(
                    f"{source}: {here}={v!r} {FORBIDDEN_KEYS[k]}; a stored config may not set it (expected it "
                    "absent, null or false). Nothing was built.")
            _walk(v, here, source, allowed)
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            _walk(v, f"{key}[{i}]", source, allowed)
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
    check_stored_config(cfg, source, version)
    return upgrade_stored_config(dict(cfg), version, source)


def upgrade_stored_config(cfg: dict, version: int, source: str = "stored config") -> dict:
    """A stored config of an older version in this version's form (called after the checks: nothing in it is
    built here; the same values, so the same run).

    Versions 1 and 2 name the stage's module by a string and keep its optimiser under ``stage.optim``; version 3
    makes ``stage.module`` a node with the optimiser and scheduler as partials and the stage's flags that the module
    takes. Version 4 renames moved classes (``MOVED_TARGETS``) and reads version 3's ``model.action``: ``off`` is the
    paper's forecaster, ``flow`` the action extension's own class (``ACTION_PLACEMENTS_V3``)."""
    if version < 3:
        cfg = _upgrade_stage_node(cfg)
    if version < 4:
        cfg = _rename_targets(cfg)
        model = cfg.get("model")
        if isinstance(model, Mapping) and model.get("_target_") == "df3.forecaster.DF3Forecaster":
            model = dict(model)
            action = model.pop("action", "off")
            action = "off" if action in (None, False) else str(action)
            scale = model.pop("action_scale", None)
            model.pop("action_hidden_dim", None)
            if action != "off":
                if action not in ACTION_PLACEMENTS_V3:
                    raise ValueError(f"{source}: model.action={action!r} was an action placement that df3 no longer "
                                     f"builds (it reads {['off', *ACTION_PLACEMENTS_V3]}; CHANGELOG.md): read this "
                                     "checkpoint with the df3 that wrote it")
                model.update(_target_=ACTION_PLACEMENTS_V3[action], action_scale=scale or [2.0, 0.1])
            cfg = {**cfg, "model": model}
    return cfg


def upgrade_state_dict(state: Mapping, version: int) -> dict:
    """A checkpoint's state dict under this version's keys (``MOVED_KEYS`` for versions before 4)."""
    if version >= 4:
        return dict(state)
    return {MOVED_KEYS.get(k, k): v for k, v in state.items()}


def _rename_targets(node):
    if isinstance(node, Mapping):
        return {k: (MOVED_TARGETS.get(v, v) if k == "_target_" else _rename_targets(v)) for k, v in node.items()}
    if isinstance(node, list):
        return [_rename_targets(v) for v in node]
    return node


def _upgrade_stage_node(cfg: dict) -> dict:
    stage = cfg.get("stage")
    if not isinstance(stage, Mapping) or not isinstance(stage.get("module"), str):
        return cfg
    stage = dict(stage)
    target, optim = MOVED_TARGETS.get(stage["module"], stage["module"]), dict(stage.pop("optim", None) or {})
    stage.pop("module")
    takes = inspect.signature(hydra.utils.get_class(target).__init__).parameters  # allowlisted above
    node = {"_target_": target, **{k: v for k, v in stage.items() if k in takes and k not in PART_NAMES}}
    node["optimizer"] = {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": optim.get("lr", 1e-3),
                         "weight_decay": optim.get("weight_decay", 0.05)}
    node["scheduler"] = {"_target_": "df3.lit.common.warmup_cosine", "_partial_": True,
                         "warmup": optim.get("warmup", 0.05)}
    return {**cfg, "stage": {**stage, "module": node}}


def load_run(path: str | Path, what: str) -> tuple[dict, dict]:
    """(checked run config, checkpoint dict) of a df3 checkpoint; ``what`` names the option it came from."""
    ckpt = read_checkpoint(path, what)
    cfg = stored_config(ckpt, path, what)
    if isinstance(ckpt.get("state_dict"), Mapping):
        ckpt["state_dict"] = upgrade_state_dict(ckpt["state_dict"], config_version(ckpt))
    return cfg, ckpt


def config_version(ckpt: Mapping) -> int:
    """The stored config's version (checkpoints written before the key existed are version 1)."""
    return (ckpt.get("hyper_parameters") or {}).get(VERSION_KEY, 1)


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


HEAD_STAGE = "foresight_head"  # the baseline's step 1 (conf/stage/foresight_head.yaml)


def same_backbone(stored: Mapping, current: Mapping) -> bool:
    """Whether a stored run's backbone config is this run's: every key equal, and the weights the same file, the
    same bytes, or (a stored path that is not on this machine: a checkpoint made in another clone, such as the
    shipped stage 1) a file of the same name."""
    stored, current = dict(stored), dict(current)
    a, b = stored.pop("checkpoint", None), current.pop("checkpoint", None)
    if stored != current:
        return False
    if a is None or b is None or a == b:
        return a == b
    if Path(a).is_file() and Path(b).is_file():
        return filecmp.cmp(a, b, shallow=False)
    return not Path(a).exists() and Path(a).name == Path(b).name


def segmenter_from_checkpoint(path: str | Path, backbone_cfg: Mapping) -> tuple[dict, dict]:
    """(segmenter config, segmenter state dict) of a stage-1 checkpoint trained on the same backbone; its whole
    stored config passes ``df3.lit.checkpoint``'s allowlist before anything of it is built."""
    cfg, ckpt = load_run(path, "stage.segmenter_ckpt")
    if "segmenter" not in cfg:
        raise ValueError(f"{path} is not a df3 segmentation checkpoint (no hyper_parameters.cfg.segmenter)")
    if not same_backbone(cfg.get("backbone", {}), backbone_cfg):
        raise ValueError(f"segmenter checkpoint {path} was trained on backbone {cfg.get('backbone')}, but this run "
                         f"uses {dict(backbone_cfg)}: its task queries cannot read these features")
    state = {k[len("segmenter."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("segmenter.")}
    return cfg["segmenter"], state


READOUT_STAGE = "readout"  # conf/stage/readout.yaml


def readout_from_checkpoint(path: str | Path, backbone_cfg: Mapping) -> tuple[dict, dict]:
    """(read-out config, read-out state dict) of a ``stage=readout`` checkpoint trained on the same backbone
    (``stage.readout_ckpt``); its whole stored config passes the allowlist before anything of it is built."""
    source = f"stage.readout_ckpt={str(path)!r}"
    cfg, ckpt = load_run(path, "stage.readout_ckpt")
    stage = (cfg.get("stage") or {}).get("name")
    if stage != READOUT_STAGE or "readout" not in cfg:
        raise ValueError(f"{source} is a stage={stage} checkpoint; expected a df3 stage={READOUT_STAGE} checkpoint "
                         "(the depth and normal read-out, df3-train stage=readout)")
    if not same_backbone(cfg.get("backbone", {}), backbone_cfg):
        raise ValueError(f"{source} was trained on backbone {cfg.get('backbone')}, but this run uses "
                         f"{dict(backbone_cfg)}: its heads cannot read these features")
    state = {k[len("readout."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("readout.")}
    if not state:
        raise ValueError(f"{source} holds no read-out weights (no state_dict key starts with 'readout.')")
    return cfg["readout"], state


FORECASTING_STAGE = "forecasting"  # conf/stage/forecasting.yaml


def forecaster_from_checkpoint(path: str | Path, backbone_cfg: Mapping) -> tuple[dict, dict, dict]:
    """(stored run config, forecaster state dict, checkpoint dict) of a stage-2 checkpoint trained on the same
    backbone (``stage.init_from``): the forecaster's trained parts only, keys relative to the forecaster; its whole
    stored config passes the allowlist above before anything of it is read."""
    source = f"stage.init_from={str(path)!r}"
    cfg, ckpt = load_run(path, "stage.init_from")
    stage = (cfg.get("stage") or {}).get("name")
    if stage != FORECASTING_STAGE:
        raise ValueError(f"{source} is a stage={stage} checkpoint; expected a df3 stage={FORECASTING_STAGE} checkpoint "
                         "(a df3-train stage=forecasting run's checkpoints/last.ckpt): its prediction queries and "
                         "fusion are what is loaded")
    if not same_backbone(cfg.get("backbone", {}), backbone_cfg):
        raise ValueError(f"{source} was trained on backbone {cfg.get('backbone')}, but this run uses "
                         f"{dict(backbone_cfg)}: its prediction queries and fusion cannot read these features")
    stored = ckpt.get("state_dict") if isinstance(ckpt.get("state_dict"), Mapping) else {}
    state = {k[len("forecaster."):]: v for k, v in stored.items() if k.startswith("forecaster.")}
    if not state:
        raise ValueError(f"{source} holds no forecaster weights (no state_dict key starts with 'forecaster.')")
    return cfg, state, ckpt


def head_from_checkpoint(path: str | Path, cfg: Mapping) -> tuple[dict, dict, dict, list[str], dict]:
    """(``stage.dpt``, PCA state, head state, ``stage.dense_tasks``, their heads' state) of a ``stage=foresight_head``
    checkpoint made for this run's features."""
    head_cfg, ckpt = load_run(path, "stage.head_ckpt")  # its stored config passes the allowlist first
    if head_cfg.get("stage", {}).get("name") != HEAD_STAGE:
        raise ValueError(f"stage.head_ckpt={str(path)!r} is not a stage={HEAD_STAGE} checkpoint (its stage.name is "
                         f"{head_cfg.get('stage', {}).get('name')!r})")
    if not same_backbone(head_cfg.get("backbone", {}), cfg["backbone"]):
        raise ValueError(f"stage.head_ckpt={str(path)!r} was trained on backbone {head_cfg.get('backbone')}, but this "
                         f"run uses {dict(cfg['backbone'])}: its PCA and head cannot read these features")
    for key in ("layers", "pca_dim"):
        theirs, ours = head_cfg.get("model", {}).get(key), cfg["model"].get(key)
        if theirs != ours:
            raise ValueError(f"stage.head_ckpt={str(path)!r} was trained with model.{key}={theirs}, this run has "
                             f"model.{key}={ours}: set the same value in both steps")
    state = ckpt["state_dict"]
    part = lambda prefix: {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}  # noqa: E731
    return (dict(head_cfg["stage"].get("dpt") or {}), part("pca."), part("head."),
            list(head_cfg["stage"].get("dense_tasks") or []), part("dense_heads."))
