"""Typed configs: the keys and types of the groups a user edits most (data, loss, stage, bench), registered with
Hydra's ConfigStore.

Each group's YAML starts from its schema (``defaults: [<group>_schema, _self_]``), so a misspelt key in an
experiment file or a value of the wrong type fails when the config is composed, naming the key, instead of being
carried along unread. The values stay in the YAML (stated once, with their comments); the schema states only what
may be there and of which type. The fusion group is checked by the fusion registry against each constructor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING


@dataclass
class DataSchema:
    """``conf/data/*.yaml`` -> ``df3.data.datamodule.DF3DataModule`` (its arguments; docs/data.md)."""

    _target_: str = MISSING
    source: str = MISSING                     # cityscapes | synthetic | synthetic_family | video
    root: str = MISSING
    synthetic: Any = None                     # the generator's config (df3.data.synthetic.SyntheticCityConfig keys)
    family: Any = None                        # data=synthetic_family: df3.data.synthetic.family.FrameFamilyConfig keys
    train_mode: str = MISSING                 # the stage's: segmentation | forecasting
    val_sets: list[str] = MISSING             # the stage's: from segmentation, eval_short, eval_mid
    image_size: list[int] = MISSING           # [H, W]
    score_at: str = "model"                   # native | model
    num_context: int = MISSING                # T
    train_strides: list[int] = MISSING
    target_strides: list[int] | None = None   # forecasting training: the forecast steps' strides (null: the context's)
    eval_stride: int = MISSING
    batch_size: int = MISSING
    val_batch_size: int | None = None
    num_workers: int = MISSING
    train_split: str = MISSING
    val_split: str = MISSING
    augment: bool | None = None
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    missing: str = MISSING                    # strict | skip
    pin_memory: bool = False
    label_frames: str = MISSING               # annotated | any
    num_targets: int = MISSING
    actions: bool = False
    targets: list[str] = field(default_factory=list)  # depth, normals: the labelled frame's (df3.data.depth_normals)
    depth_source: str = "disparity"           # disparity (official disparity + camera) | pseudo (depth/ pseudo-labels)
    depth_alignment: str | None = None        # null (metric depth) | median | lstsq (relative pseudo-depth)
    # data=video (df3.data.video); the other sources ignore them
    context_step_s: float = 3 / 17            # seconds per context step (Cityscapes' stride 3 at 17 fps)
    val_fraction: float = 0.2                 # share of the sources (by a hash of each path) in the val split
    index_dir: str | None = None              # the index cache and split.json (null: <root>/.df3_index)
    videos: list[str] | None = None           # the sources to read, relative to root (null: all under root)
    frames_fps: float = 17.0                  # frame rate of a folder of frames (it has no timestamps)


@dataclass
class FeatureLossSchema:
    """``conf/loss/feature.yaml`` -> ``df3.losses.FeatureLoss`` (docs/forecaster.md, *Loss*)."""

    _target_: str = MISSING
    lambda_huber: float = MISSING
    lambda_nce: float = MISSING
    nce_temperature: float = MISSING
    huber_delta: float = MISSING
    lambda_task: float = MISSING
    supervise: str = MISSING                  # last | all | rollout


@dataclass
class ModuleSchema:
    """``stage.module``: the LightningModule's ``_target_`` (df3.lit.checkpoint.ALLOWED_MODULES) and the arguments
    that are not parts (df3.lit.build): the optimiser and scheduler as ``_partial_`` nodes (their own constructors
    check their keyword arguments), plus a stage's own flags (the subclasses below)."""

    _target_: str = MISSING
    optimizer: Any = MISSING                  # {_target_: torch.optim.AdamW, _partial_: true, lr, weight_decay}
    scheduler: Any = MISSING                  # {_target_: df3.lit.common.warmup_cosine, _partial_: true, warmup}


@dataclass
class ForecastingModuleSchema(ModuleSchema):
    feature_cache: bool = False
    context_cache: bool = False


@dataclass
class SegmentationModuleSchema(ModuleSchema):
    feature_cache: bool = False
    export: str | None = None


@dataclass
class ReadoutModuleSchema(ModuleSchema):
    feature_cache: bool = False
    export: str | None = None


@dataclass
class PretrainModuleSchema(ModuleSchema):
    context_layer: int = MISSING
    mask_ratio: list[float] = MISSING
    aux_weight: float = MISSING
    export: str | None = None


@dataclass
class ForesightHeadModuleSchema(ModuleSchema):
    pca_batches: int = MISSING
    dpt: dict[str, Any] = field(default_factory=dict)
    dense_tasks: list[str] = field(default_factory=list)


@dataclass
class ForesightModuleSchema(ModuleSchema):
    pca_batches: int = MISSING


@dataclass
class StageSchema:
    """What every ``conf/stage/*.yaml`` holds: its schedule, loaders and LightningModule."""

    name: str = MISSING
    epochs: int = MISSING
    val_every: int = MISSING                  # epochs between validations
    train_mode: str = MISSING                 # data.train_mode reads it
    val_sets: list[str] = MISSING             # data.val_sets reads it
    monitor: str = MISSING


@dataclass
class PretrainStageSchema(StageSchema):
    objective: str = MISSING
    mask_ratio: list[float] = MISSING
    aux_weight: float = MISSING
    init_values: float = MISSING
    export: str | None = None
    feature_cache: bool = False
    module: PretrainModuleSchema = field(default_factory=PretrainModuleSchema)


@dataclass
class SegmentationStageSchema(StageSchema):
    feature_cache: bool = False
    export: str | None = None
    module: SegmentationModuleSchema = field(default_factory=SegmentationModuleSchema)


@dataclass
class ReadoutStageSchema(StageSchema):
    feature_cache: bool = False
    export: str | None = None
    module: ReadoutModuleSchema = field(default_factory=ReadoutModuleSchema)


@dataclass
class ForecastingStageSchema(StageSchema):
    segmenter_ckpt: str | None = None
    readout_ckpt: str | None = None           # a stage=readout checkpoint: depth and normal rows (df3.dense_readout)
    init_from: str | None = None              # a stage-2 checkpoint whose forecaster weights the run starts from
    feature_cache: bool = False
    context_cache: bool = False
    module: ForecastingModuleSchema = field(default_factory=ForecastingModuleSchema)


@dataclass
class ForesightHeadStageSchema(StageSchema):
    pca_batches: int = MISSING
    dpt: dict[str, Any] = field(default_factory=dict)   # df3.baselines.dpt.DPTHead keyword arguments
    dense_tasks: list[str] = field(default_factory=list)  # depth, normals: a DPT head each, beside segmentation's
    module: ForesightHeadModuleSchema = field(default_factory=ForesightHeadModuleSchema)


@dataclass
class ForesightStageSchema(StageSchema):
    head_ckpt: str | None = None
    pca_batches: int = MISSING
    module: ForesightModuleSchema = field(default_factory=ForesightModuleSchema)


@dataclass
class BenchSchema:
    """``conf/bench/*.yaml`` (the presets, from ``common.yaml``) -> what ``df3.bench.run_bench`` reads
    (docs/benchmarks.md). Nested settings a method may override (backbone, segmenter, foresight, dpt) and the
    method table stay untyped: their readers check them."""

    preset: str = MISSING
    backbone: Any = MISSING                   # FrozenViT keyword args (source, name, checkpoint, context_layer, ...)
    image_size: list[int] = MISSING           # [H, W]
    window: Any = None                        # [h, w] or null (the whole image)
    num_context: int = MISSING
    segmenter: Any = None
    foresight: Any = None                     # ForesightForecaster keyword arguments
    dpt: Any = None                           # DPTHead keyword arguments
    methods: dict[str, Any] = field(default_factory=dict)   # name -> {pipeline, fusion, ...} (df3.bench.PIPELINES)
    fusions: dict[str, Any] = field(default_factory=dict)   # the fusion group's options (bench.yaml's defaults)
    only: list[str] | None = None
    action: str = "off"
    candidates: Any = None                    # {ks: [...], steps: [...]}
    measure: list[str] = MISSING
    batch_size: int = 1
    window_batch: int | None = None           # windows per pass through a method (null: all at once)
    repeats: int = MISSING
    warmup: int = MISSING
    device: str = "auto"
    tf32: bool = False
    dtype: str = "float32"                    # float32 | bfloat16 (latency and memory under torch.autocast)
    compile: Any = False                      # bool or torch.compile keyword arguments
    memory_jobs: int = 1
    memory_warmup: int = 1
    output: str | None = None
    seed: int = 0
    ratios_vs: Any = "foresight"              # a method or a list of them
    targets_preset: str | None = None
    targets: dict[str, Any] = field(default_factory=dict)


SCHEMAS = {("bench", "bench_schema"): BenchSchema, ("data", "data_schema"): DataSchema,
           ("loss", "feature_schema"): FeatureLossSchema,
           ("stage", "pretrain_schema"): PretrainStageSchema, ("stage", "segmentation_schema"): SegmentationStageSchema,
           ("stage", "forecasting_schema"): ForecastingStageSchema, ("stage", "readout_schema"): ReadoutStageSchema,
           ("stage", "foresight_head_schema"): ForesightHeadStageSchema,
           ("stage", "foresight_schema"): ForesightStageSchema}


def register_schemas() -> None:
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for (group, name), node in SCHEMAS.items():
        store.store(group=group, name=name, node=node, package=group)
