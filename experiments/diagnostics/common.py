"""What the diagnostics in this folder share: a forecasting checkpoint and its synthetic world's val split."""
from df3.data import synthetic
from df3.data.cityscapes import CityscapesSequences
from df3.eval.ceiling import snippet_index
from df3.lit.build import load_forecasting


def load_val(checkpoint: str, horizon: str):
    """-> (module in eval mode, world config, snippet index, val dataset at ``horizon``, patch grid (h, w))."""
    module, _ = load_forecasting(checkpoint)
    module.eval()
    cfg = module.run_config["data"]
    world = synthetic.SyntheticCityConfig.from_dict(cfg["synthetic"])
    ds = CityscapesSequences(cfg["root"], "val", "eval", horizon=horizon, image_size=cfg["image_size"],
                             num_context=cfg["num_context"], eval_stride=cfg["eval_stride"], augment=False,
                             actions=bool(cfg.get("actions")))
    patch = module.backbone.patch_size
    return module, world, snippet_index(world), ds, (ds.image_size[0] // patch, ds.image_size[1] // patch)


def locate(batch, snippets, b: int) -> tuple[tuple[str, int], int, int]:
    """Sample ``b`` of an eval batch in its world: ((split, index) of its snippet, the plan index of its last context
    frame, the plan index of its last target frame)."""
    index = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
    offset = int(batch["annotated_frame_id"][b]) - synthetic.ANNOTATED_INDEX
    return index, int(batch["context_frame_ids"][b, -1]) - offset, int(batch["target_frame_ids"][b, -1]) - offset
