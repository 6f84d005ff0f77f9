"""Wiring: the stage's LightningModule is built by ``_target_`` (``stage.module``) with its parts handed in.

As in lightning-hydra-template (``model = hydra.utils.instantiate(cfg.model)``, the network, optimiser and
scheduler arriving as arguments), with one difference: the frozen backbone is shared by the parts that run on it
(the forecaster and the stage-1 segmenter read the same terminal blocks), so the parts are built here, once each,
from their own config groups, and handed to the module by name. A module's constructor names what it takes;
``PARTS`` says how each part is built; everything else the module takes is in its ``stage.module`` node (the
optimiser and scheduler as ``_partial_``, flags such as ``feature_cache``). The modules never read the run config.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable, Mapping
from contextlib import nullcontext
from copy import deepcopy
from pathlib import Path

import hydra
import torch
from hydra.errors import InstantiationException

from df3.baselines.dpt import DenseHeads
from df3.baselines.foresight import FeaturePCA, ForesightForecaster, resolve_layers
from df3.data.synthetic import SyntheticCityConfig, world_at, world_dir_name
from df3.lit.checkpoint import (
    forecaster_from_checkpoint,
    head_from_checkpoint,
    load_run,
    readout_from_checkpoint,
    segmenter_from_checkpoint,
)
from df3.lit.common import build_backbone, is_backbone_key, window_of
from df3.lit.foresight import build_head
from df3.utils.cfg import plain

DF3_MODELS = ("df3.forecaster.DF3Forecaster",  # conf/model/df3.yaml
              "df3.actions.forecaster.ActionConditionedForecaster")  # conf/model/df3_actions.yaml
FORESIGHT_MODEL = f"{ForesightForecaster.__module__}.{ForesightForecaster.__qualname__}"  # conf/model/foresight.yaml
log = logging.getLogger("df3")


def require_foresight_model(cfg: Mapping, stage: str) -> None:
    """Both stages of the baseline build its predictor's config (``model=foresight``); the stage group does not pick
    the model group for the user, so a run that forgot it is told here, before anything is built."""
    target = (cfg.get("model") or {}).get("_target_")
    if target != FORESIGHT_MODEL:
        raise ValueError(f"stage={stage} trains the DINO-Foresight-style baseline: pass model=foresight with it "
                         f"(model._target_ is {target!r}, expected {FORESIGHT_MODEL!r})")


class Parts:
    """The parts of one run, each built on first use and then shared (``parts["backbone"]`` is one object)."""

    def __init__(self, cfg: dict, from_checkpoint: bool = False):
        self.cfg, self.from_checkpoint = cfg, from_checkpoint
        self.built: dict[str, object] = {}

    def __getitem__(self, name: str):
        if name not in self.built:
            try:
                self.built[name] = PARTS[name](self)
            except InstantiationException as e:
                if not self.from_checkpoint:
                    raise
                raise ValueError(f"the checkpoint's stored config does not build its {name!r} with this df3: "
                                 f"{e.__cause__ or e}. It was written by another version of df3 (a key this one "
                                 "does not know, or lacks): use that version, or retrain") from e
        return self.built[name]


def _df3_model(parts: Parts) -> dict:
    model = parts.cfg.get("model") or {}
    if model.get("_target_") not in DF3_MODELS:
        raise ValueError(f"stage={parts.cfg['stage']['name']} trains DF³: pass model=df3 with it (model._target_ is "
                         f"{model.get('_target_')!r}, expected one of {DF3_MODELS})")
    return model


def _foresight_model(parts: Parts) -> dict:
    require_foresight_model(parts.cfg, parts.cfg["stage"]["name"])
    return parts.cfg["model"]


def _forecaster(parts: Parts):
    """DF³ (the model group) on the shared backbone, at the window size, with the fusion group; a run that trains with
    ``stage.init_from`` starts from that forecasting checkpoint's trained parts (``init_forecaster``)."""
    forecaster = hydra.utils.instantiate(_df3_model(parts), backbone=parts["backbone"],
                                         image_size=parts["window"], fusion=parts.cfg["fusion"], _convert_="all")
    init_from = parts.cfg["stage"].get("init_from")
    if init_from and not parts.from_checkpoint:  # rebuilt from a checkpoint: its own weights come next
        init_forecaster(forecaster, init_from, parts.cfg)
    return forecaster


def init_forecaster(forecaster, path, cfg: Mapping) -> None:
    """Fine-tuning: load the prediction queries and fusion (every non-backbone tensor of the forecaster) of the
    stage-2 checkpoint at ``path`` into ``forecaster``, exactly, or refuse naming the keys that do not fit. The
    backbone stays the run's own; the optimiser, step and schedule are the new run's (nothing else is read)."""
    stored, state, ckpt = forecaster_from_checkpoint(path, cfg["backbone"])
    state = {k: v for k, v in state.items() if not is_backbone_key(k)}
    here = {k: v for k, v in forecaster.state_dict().items() if not is_backbone_key(k)}
    shapes = [f"forecaster.{k} is {list(state[k].shape)} in the file, {list(v.shape)} here"
              for k, v in here.items() if k in state and state[k].shape != v.shape]
    missing = [f"forecaster.{k}" for k in here if k not in state]
    unexpected = [f"forecaster.{k}" for k in state if k not in here]
    if shapes or missing or unexpected:
        named = [*shapes[:3], *(f"{what} ({len(keys)}): {keys[:5]}" for what, keys in
                                (("missing", missing), ("unexpected", unexpected)) if keys)]
        raise ValueError(f"stage.init_from={str(path)!r} does not fit this forecaster: {'; '.join(named)}. The file "
                         f"was trained with {_shape_keys(stored)}, this run has {_shape_keys(cfg)}: set the same "
                         "(prediction_queries has one row per token of a window, so the window size must match too)")
    forecaster.load_state_dict(state, strict=False)
    values = sum(v.numel() for v in state.values())
    log.info("stage.init_from: forecaster weights (prediction queries, fusion: %d tensors, %s values) from %s "
             "(stage=forecasting, data.source=%s, step %s); the backbone, read-out, optimiser, step and LR schedule "
             "are this run's", len(state), f"{values:,}", path, (stored.get("data") or {}).get("source"),
             ckpt.get("global_step"))


def _shape_keys(cfg: Mapping) -> dict:
    """The keys of a run config that shape the forecaster's trained parts (as ``init_forecaster`` reports them)."""
    model = cfg.get("model") or {}
    return {"model._target_": model.get("_target_"), "model.num_context": model.get("num_context"),
            "fusion": (cfg.get("fusion") or {}).get("name"),
            "window": list(window_of(cfg)[0]) if (cfg.get("data") or {}).get("image_size") else None}


def _head_checkpoint(parts: Parts):
    """(``stage.dpt``, PCA state, head state, dense tasks, their heads' state) of the baseline's step 1
    (``stage.head_ckpt``), or None."""
    head_ckpt = parts.cfg["stage"].get("head_ckpt")
    return head_from_checkpoint(head_ckpt, parts.cfg) if head_ckpt else None


def _predictor(parts: Parts):
    """The DINO-Foresight-style predictor (model=foresight) on the shared backbone, in step 1's PCA when there
    is a ``stage.head_ckpt``."""
    predictor = hydra.utils.instantiate(_foresight_model(parts), backbone=parts["backbone"],
                                        image_size=parts["window"], _convert_="all")
    if parts["head_checkpoint"] is not None:
        predictor.pca.load_state_dict(parts["head_checkpoint"][1])
    return predictor


def _frozen_head(parts: Parts):
    """Step 1's DPT head (``stage.head_ckpt``), frozen, or None: the baseline's read-out."""
    if parts["head_checkpoint"] is None:
        return None
    dpt, _, state, _, _ = parts["head_checkpoint"]
    head = build_head(parts["backbone"], len(parts["predictor"].layers), dpt)
    head.load_state_dict(state)
    return head.requires_grad_(False).eval()


def _frozen_dense_heads(parts: Parts):
    """Step 1's depth and normal DPT heads (``stage.head_ckpt`` trained with ``stage.dense_tasks``), frozen, or
    None; built without moving the run's random stream, as ``_frozen_readout``."""
    if parts["head_checkpoint"] is None or not parts["head_checkpoint"][3]:
        return None
    dpt, _, _, tasks, state = parts["head_checkpoint"]
    with torch.random.fork_rng(devices=[]):
        heads = DenseHeads(parts["backbone"], len(parts["predictor"].layers), dpt, tasks)
    heads.load_state_dict(state)
    return heads.requires_grad_(False).eval()


def _feature_layers(parts: Parts) -> list[int]:
    """The blocks whose features the baseline reads (model.layers, resolved on the backbone)."""
    return resolve_layers(parts["backbone"], _foresight_model(parts).get("layers"))


def _pca(parts: Parts):
    """The baseline's feature PCA (model.pca_dim components of the multi-layer features), unfitted."""
    dim = len(parts["feature_layers"]) * parts["backbone"].embed_dim
    return FeaturePCA(dim, min(int(_foresight_model(parts)["pca_dim"]), dim))


def _segmenter(parts: Parts):
    """Stage 1's task queries and heads, from the segmenter group, on the shared backbone (to be trained)."""
    return hydra.utils.instantiate(parts.cfg["segmenter"], backbone=parts["backbone"], image_size=parts["window"],
                                   _convert_="all")


def _frozen(parts: Parts, name: str, read: Callable):
    """A frozen read-out of stage 2 (``name``: segmenter, readout) from ``stage.<name>_ckpt`` (its config and weights,
    ``read``), or None. Its config is recorded as ``stage.<name>_cfg`` in the run config, so that a forecasting
    checkpoint rebuilds it (``from_checkpoint``: the weights then come with the forecasting checkpoint)."""
    stage = parts.cfg["stage"]
    path, state = stage.get(f"{name}_ckpt"), None
    if path and not parts.from_checkpoint:
        stage[f"{name}_cfg"], state = read(path, parts.cfg["backbone"])
    if not stage.get(f"{name}_cfg"):
        return None
    return _frozen_part(stage[f"{name}_cfg"], state, parts["backbone"], parts["window"], name, path)


def _frozen_part(cfg: Mapping, state: Mapping | None, backbone, window, name: str, path):
    """A read-out built from its stored config on ``backbone`` at ``window``, with ``state`` (its trained tensors,
    every one of them expected), frozen."""
    part = hydra.utils.instantiate(cfg, backbone=backbone, image_size=window, _convert_="all")
    if state is not None:
        result = part.load_state_dict(state, strict=False)
        bad = [k for k in result.missing_keys if not k.startswith("backbone.")] + result.unexpected_keys
        if bad:
            raise RuntimeError(f"{name} checkpoint {path} does not fit its own config: {bad[:5]}")
    return part.requires_grad_(False).eval()


def load_readout(path: str | Path, module):
    """A ``stage=readout`` checkpoint's depth and normal read-out on a loaded forecasting module's backbone and
    window (df3-predict ``readout_ckpt``), frozen; refused when it was trained on another backbone."""
    cfg, state = readout_from_checkpoint(path, module.run_config["backbone"])
    return _frozen_part(cfg, state, module.backbone, module.window, "readout", path)


def load_segmenter(path: str | Path, module):
    """A stage-1 checkpoint's segmenter on a loaded forecasting module's backbone and window, frozen (another read-out
    of the same forecasts); refused when it was trained on another backbone."""
    cfg, state = segmenter_from_checkpoint(path, module.run_config["backbone"])
    return _frozen_part(cfg, state, module.backbone, module.window, "segmenter", path)


def _frozen_segmenter(parts: Parts):
    """Stage 2's segmentation read-out: the stage-1 segmenter of ``stage.segmenter_ckpt``, frozen, or None."""
    return _frozen(parts, "segmenter", segmenter_from_checkpoint)


def _frozen_readout(parts: Parts):
    """Stage 2's depth and normal read-out: the heads of ``stage.readout_ckpt``, frozen, or None. Its weights come
    from a file, so building it leaves the run's random stream where it was: stage 2 trains the same forecaster, and
    its segmentation rows are the same, with or without a read-out."""
    with torch.random.fork_rng(devices=[]):
        return _frozen(parts, "readout", readout_from_checkpoint)


def _readout(parts: Parts):
    """The depth and normal read-out (readout group) on the shared backbone, to be trained."""
    return hydra.utils.instantiate(parts.cfg["readout"], backbone=parts["backbone"], image_size=parts["window"],
                                   _convert_="all")


def _vit(parts: Parts):
    """stage=pretrain's network: the backbone group's timm architecture from random init, with the stage's
    layer-scale init (the same architecture the frozen backbone loads it into)."""
    import timm

    bb = parts.cfg["backbone"]
    if bb["source"] != "timm":
        raise ValueError(f"stage=pretrain trains timm ViTs; backbone.source={bb['source']!r}")
    if bb.get("checkpoint"):  # the stage does not rewrite the backbone group; it says what it would ignore
        raise ValueError(f"stage=pretrain trains the ViT from random init and would not read "
                         f"backbone.checkpoint={bb['checkpoint']!r}: pass backbone.checkpoint=null "
                         "(experiment=pretrain_family does)")
    kwargs = dict(bb.get("model_kwargs") or {})
    kwargs.setdefault("init_values", parts.cfg["stage"]["init_values"])
    return timm.create_model(bb["name"], num_classes=0, **kwargs)


def _loss(parts: Parts):
    return hydra.utils.instantiate(parts.cfg["loss"], num_prefix_tokens=parts["backbone"].num_prefix_tokens)


PARTS: dict[str, Callable[[Parts], object]] = {
    "config": lambda p: p.cfg,                              # the resolved run config (kept in checkpoints)
    "backbone": lambda p: build_backbone(p.cfg),            # the frozen ViT (df3.backbone.FrozenViT)
    "window": lambda p: window_of(p.cfg)[0],                # (H, W) the models run at
    "stride": lambda p: window_of(p.cfg)[1],                # the windows' stride over the data image
    "forecaster": _forecaster,
    "head_checkpoint": _head_checkpoint,
    "predictor": _predictor,
    "frozen_head": _frozen_head,
    "frozen_dense_heads": _frozen_dense_heads,
    "feature_layers": _feature_layers,
    "pca": _pca,
    "segmenter": _segmenter,
    "frozen_segmenter": _frozen_segmenter,
    "readout": _readout,
    "frozen_readout": _frozen_readout,
    "vit": _vit,
    "loss": _loss,
    "val_sets": lambda p: list(p.cfg["data"]["val_sets"]),  # the data group's, in loader order
    "train_mode": lambda p: p.cfg["data"]["train_mode"],
    "num_targets": lambda p: int(p.cfg["data"].get("num_targets", 1)),
    "actions": lambda p: bool(p.cfg["data"].get("actions")),
}


def build_module(cfg: Mapping, from_checkpoint: bool = False):
    """The LightningModule ``stage.module`` names, with the parts its constructor asks for.

    ``from_checkpoint``: the weights will come from a checkpoint of this run (the frozen stage-1 segmenter is built
    from the stored ``stage.segmenter_cfg`` instead of reading ``stage.segmenter_ckpt`` again)."""
    cfg = plain(cfg)
    node = deepcopy(cfg["stage"]["module"])
    if not isinstance(node, Mapping) or "_target_" not in node:
        raise ValueError(f"stage.module={node!r}: expected a node with the LightningModule's _target_ "
                         "(conf/stage/*.yaml)")
    cls = hydra.utils.get_class(node["_target_"])
    wanted = [n for n in inspect.signature(cls.__init__).parameters if n in PARTS and n not in node]
    # the node's own arguments through Hydra (the optimiser and scheduler partials); the parts, built objects,
    # are handed to the constructor directly (Hydra would copy them into a config and instantiate inside them)
    factory = hydra.utils.instantiate(node, _partial_=True, _convert_="all")
    with torch.random.fork_rng(devices=[]) if from_checkpoint else nullcontext():
        if from_checkpoint:  # seeded as train() built it: a random-init backbone (checkpoint null) is not in the
            torch.manual_seed(int(cfg.get("seed", 0)))  # file and must come back the same
        parts = Parts(cfg, from_checkpoint)
        return factory(**{n: parts[n] for n in wanted})


HORIZON_SETS = {"short": ["eval_short"], "mid": ["eval_mid"], "both": ["eval_short", "eval_mid"]}


EVAL_MODEL_KEYS = ("context_attention", "rollout_warp")  # model keys an evaluation may change: none shapes a parameter


def load_forecasting(checkpoint: str | Path, data_overrides: Mapping | None = None, horizon: str = "both",
                     model_overrides: Mapping | None = None, data_dir: str | Path | None = None,
                     readout: str | Path | None = None):
    """A ``ForecastingModule`` rebuilt from its checkpoint (weights_only=True; the stored config passes
    allowlist above first). ``data_overrides`` and ``model_overrides`` (``EVAL_MODEL_KEYS`` only) are the user's
    own (command line). ``data_overrides["synthetic"]`` changes keys of the stored world's config (e.g. its seed:
    another world of the same generator); that world is read (and generated) at ``data_dir / <its folder>`` unless
    a ``root`` is given.

    The file does not decide where anything is written: a synthetic world is generated only at a ``data.root``
    the user gave (or under the user's ``data_dir``); at the stored one it must already exist
    (``data.generate=false``). ``data_overrides["source"]`` other than the stored one (e.g. ``video``: the same
    forecaster on your own camera's videos, df3.data.video) needs a ``root`` with it: the stored one holds the
    checkpoint's own training data.

    ``readout``: a ``stage=readout`` checkpoint on the same backbone that reads the forecast as depth and normals,
    in place of the forecaster's own read-out (if it had one); ``data.targets`` then loads its tasks."""
    if horizon not in HORIZON_SETS:
        raise ValueError(f"horizon={horizon!r}; expected one of {sorted(HORIZON_SETS)}")
    run_cfg, ckpt = load_run(checkpoint, "checkpoint")
    if (run_cfg.get("stage") or {}).get("name") != "forecasting" or not isinstance(run_cfg.get("data"), Mapping):
        raise ValueError(f"checkpoint={str(checkpoint)!r} is not a df3 forecasting checkpoint")
    user = {k: v for k, v in dict(data_overrides or {}).items() if v is not None}
    world = {k: v for k, v in dict(user.pop("synthetic", None) or {}).items() if v is not None}
    source = run_cfg["data"].get("source")
    if user.get("source", source) != source and "root" not in user:
        raise ValueError(f"data.source={user['source']!r}: checkpoint={str(checkpoint)!r} was trained on "
                         f"data.source={source!r} at {run_cfg['data'].get('root')!r}; give data.root=<the folder of "
                         f"the {user['source']} data> with it")
    if user.get("source") == "synthetic" and source != "synthetic":  # e.g. a forecaster of your videos, scored on
        # a labelled world: the world at data.root, as its marker describes it (nothing is generated)
        user["synthetic"] = SyntheticCityConfig.from_dict({**world_at(user["root"]).to_dict(), **world}).to_dict()
        world = {}
    if world:
        if run_cfg["data"].get("source") != "synthetic":
            raise ValueError(f"data.synthetic={world}: checkpoint={str(checkpoint)!r} was not trained on the "
                             f"synthetic world (data.source={run_cfg['data'].get('source')!r})")
        user["synthetic"] = SyntheticCityConfig.from_dict({**run_cfg["data"]["synthetic"], **world}).to_dict()
        if "root" not in user:
            if data_dir is None:
                raise ValueError(f"data.synthetic={world} names another world: give data.root=<dir> or paths.data_dir")
            user["root"] = str(Path(data_dir) / world_dir_name(user["synthetic"]))
    run_cfg["data"] = {**run_cfg["data"], **user, "val_sets": HORIZON_SETS[horizon], "generate": "root" in user}
    model = {k: v for k, v in dict(model_overrides or {}).items() if v is not None}
    if set(model) - set(EVAL_MODEL_KEYS):
        raise ValueError(f"model.{sorted(set(model) - set(EVAL_MODEL_KEYS))[0]}: an evaluation may change only "
                         f"{['model.' + k for k in EVAL_MODEL_KEYS]} of a checkpoint's model (the others shape its "
                         "parameters)")
    run_cfg["model"] = {**run_cfg["model"], **model}
    state = ckpt["state_dict"]
    if readout:
        readout_cfg, readout_state = readout_from_checkpoint(readout, run_cfg["backbone"])
        run_cfg["stage"] = {**run_cfg["stage"], "readout_ckpt": str(readout), "readout_cfg": readout_cfg}
        run_cfg["data"]["targets"] = list(user.get("targets") or readout_cfg.get("tasks") or [])
        state = {**{k: v for k, v in state.items() if not k.startswith("readout.")},
                 **{f"readout.{k}": v for k, v in readout_state.items()}}
    module = build_module(run_cfg, from_checkpoint=True)
    module.load_state_dict(state)
    return module, run_cfg
