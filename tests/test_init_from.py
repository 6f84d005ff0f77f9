"""stage.init_from: stage 2 fine-tunes an existing forecaster (weights only, through the checkpoint allowlist).

One tiny forecasting checkpoint (its trained parts perturbed off their init, a stage-1 segmenter inside, a step
counter of 7) is written once and shared: it loads exactly and alone, a forecaster of another shape is refused by
key, a file that is not a stage-2 checkpoint (or whose stored config names foreign code) is refused by name, and one
real df3-train step on videos starts at step 0 with a fresh optimiser.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import lightning as L
import pytest
import torch

from df3.cli.runner import train
from df3.lit.build import build_module
from df3.lit.checkpoint import UntrustedConfigError
from df3.lit.common import is_backbone_key
from df3.utils.cfg import plain
from test_data_video import write_video
from test_pipeline import TINY, compose_train, save_module

WINDOW = ["data.image_size=[64,64]"]  # the videos' size: the file's window and the fine-tuning run's are one


def cfg_of(tmp: Path, *extra: str) -> dict:
    return plain(compose_train(["stage=forecasting", *TINY, *WINDOW, f"paths.data_dir={tmp / 'data'}",
                                f"paths.output_dir={tmp / 'run'}", *extra]))


def built(cfg: dict, seed: int = 0):
    L.seed_everything(seed, verbose=False)  # as df3.cli.runner.train seeds before building
    return build_module(cfg)


def perturbed_stage2(tmp: Path) -> Path:
    """``tmp/stage2/last.ckpt``: a stage-2 checkpoint at ``cfg_of``'s settings, with a stage-1 segmenter and the
    forecaster's trained parts moved off their init (zero-init gates and shortcuts would hide a wrong load)."""
    cfg = cfg_of(tmp)
    module = built({**cfg, "stage": {**cfg["stage"], "segmenter_cfg": cfg["segmenter"]}})
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in module.forecaster.parameters():
            if p.requires_grad:
                p.add_(0.1 * torch.randn(p.shape, generator=g))
    return save_module(module, tmp / "stage2" / "last.ckpt")


def trained_parts(module) -> dict[str, torch.Tensor]:
    return {k: v for k, v in module.forecaster.state_dict().items() if not is_backbone_key(k)}


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("init_from")


@pytest.fixture(scope="module")
def source(tmp) -> Path:
    """A stage-2 checkpoint of the synthetic world: forecaster perturbed, a stage-1 segmenter, global_step 7."""
    path = perturbed_stage2(tmp)
    ckpt = torch.load(path, weights_only=True)
    assert any(k.startswith("segmenter.") for k in ckpt["state_dict"])
    torch.save({**ckpt, "global_step": 7, "epoch": 3}, path)  # as if it had trained: the new run must not resume
    return path


def test_the_forecaster_loads_exactly_and_the_backbone_and_read_out_stay_the_runs(tmp, source, caplog):
    file = {k[len("forecaster."):]: v for k, v in torch.load(source, weights_only=True)["state_dict"].items()
            if k.startswith("forecaster.")}
    with caplog.at_level(logging.INFO, logger="df3"):
        module = built(cfg_of(tmp, f"stage.init_from={source}"), seed=1)
    here = trained_parts(module)
    assert here.keys() == file.keys() and all(torch.equal(here[k], file[k]) for k in file)
    assert "prediction_queries" in file and any(k.startswith("fusion.") for k in file)

    fresh = built(cfg_of(tmp), seed=1)  # the same run without the key
    assert not torch.equal(fresh.forecaster.prediction_queries, module.forecaster.prediction_queries)
    ours, theirs = module.backbone.state_dict(), fresh.backbone.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)  # seed 1's, not 0's
    assert not all(torch.equal(ours[k], v) for k, v in built(cfg_of(tmp), seed=0).backbone.state_dict().items())
    assert module.segmenter is None  # the file's stage-1 segmenter is not the read-out: stage.segmenter_ckpt is
    lines = [r.getMessage() for r in caplog.records if "stage.init_from" in r.getMessage()]
    assert len(lines) == 1 and str(source) in lines[0] and f"{len(file)} tensors" in lines[0] and "step 7" in lines[0]

    # a run rebuilt from its own checkpoint (df3-eval, the stream) does not read stage.init_from again
    gone = module.run_config | {"stage": {**module.run_config["stage"], "init_from": str(tmp / "gone.ckpt")}}
    assert build_module(gone, from_checkpoint=True).forecaster.prediction_queries.shape == (21, 64)


@pytest.mark.parametrize("override, named", [
    ("fusion=concat", r"missing \(\d+\): \['forecaster\.fusion\..*unexpected \(\d+\): \['forecaster\.fusion\."),
    ("fusion.hidden_dim=8", r"forecaster\.fusion\.\S+ is \[\d+(, \d+)*\] in the file, \[\d+(, \d+)*\] here"),
    ("data.image_size=[64,128]", re.escape("forecaster.prediction_queries is [21, 64] in the file, [37, 64] here")),
])
def test_a_forecaster_of_another_shape_is_refused_naming_the_keys(tmp, source, override, named):
    with pytest.raises(ValueError, match=re.escape(f"stage.init_from='{source}' does not fit this forecaster: ")
                       + ".*" + named):
        built(cfg_of(tmp, f"stage.init_from={source}", override))


def test_another_backbone_is_refused(tmp, source):
    with pytest.raises(ValueError, match=re.escape(f"stage.init_from='{source}' was trained on backbone")):
        built(cfg_of(tmp, f"stage.init_from={source}", "backbone.context_layer=1"))


def test_a_file_that_is_not_a_stage2_checkpoint_is_refused_naming_it(tmp):
    seg = save_module(built(plain(compose_train(["stage=segmentation", *TINY, *WINDOW, f"paths.data_dir={tmp / 'data'}",
                                          f"paths.output_dir={tmp / 'seg'}"]))), tmp / "foreign" / "seg.ckpt")
    weights, tensor, junk = tmp / "foreign" / "weights.pt", tmp / "foreign" / "tensor.pt", tmp / "foreign" / "junk.ckpt"
    torch.save({"prediction_queries": torch.zeros(21, 64)}, weights)
    torch.save(torch.zeros(21, 64), tensor)
    junk.write_bytes(b"not a checkpoint")
    for path, what in [(seg, "is a stage=segmentation checkpoint; expected a df3 stage=forecasting checkpoint"),
                       (weights, "is not a df3 checkpoint (no hyper_parameters.cfg)"),
                       (tensor, "holds a Tensor, not a df3 checkpoint"),
                       (junk, "is not a df3 checkpoint: torch.load(weights_only=True) cannot read it")]:
        with pytest.raises(ValueError, match=re.escape(f"stage.init_from='{path}' {what}")):
            built(cfg_of(tmp, f"stage.init_from={path}"))
    with pytest.raises(FileNotFoundError, match=re.escape(f"stage.init_from='{tmp / 'none.ckpt'}' does not exist")):
        built(cfg_of(tmp, f"stage.init_from={tmp / 'none.ckpt'}"))


def test_a_stored_config_naming_foreign_code_is_refused_before_anything_is_built(tmp, source):
    victim = tmp / "victim.txt"
    victim.write_text("precious")
    ckpt = torch.load(source, weights_only=True)
    ckpt["hyper_parameters"]["cfg"]["model"] = {"_target_": "builtins.open", "file": str(victim), "mode": "w"}
    crafted = tmp / "foreign" / "crafted.ckpt"
    crafted.parent.mkdir(exist_ok=True)
    torch.save(ckpt, crafted)
    with pytest.raises(UntrustedConfigError, match=re.escape(f"stage.init_from='{crafted}': model._target_=")):
        built(cfg_of(tmp, f"stage.init_from={crafted}"))
    assert victim.read_text() == "precious"


def test_one_fine_tuning_step_on_videos_starts_fresh(tmp, source):
    """df3-train data=video stage.init_from=<the synthetic world's forecaster>: step 1 of a new run (the file says 7),
    the optimiser's first step, the loaded weights moved by it."""
    root = tmp / "videos"
    for i in range(3):
        write_video(root / f"cam{i}.mp4", 40)
    backbone = [o for o in TINY if o.startswith("backbone")]  # the file's
    cfg = compose_train(["stage=forecasting", *backbone, "data=video", f"data.root={root}", *WINDOW,
                         "data.batch_size=2", "data.num_workers=0", "data.augment=false", "data.val_fraction=0.4",
                         "data.max_val_samples=2", "trainer.max_steps=1", "trainer.enable_progress_bar=false",
                         "callbacks.progress_bar=null", "logger=none", f"paths.output_dir={tmp / 'finetune'}",
                         f"stage.init_from={source}"])
    assert cfg.data.source == "video"
    summary = train(cfg)
    module = summary["module"]
    assert summary["global_step"] == 1 and module.trainer.current_epoch <= 1
    opt = module.trainer.optimizers[0]
    assert int(opt.state[module.forecaster.prediction_queries]["step"]) == 1
    loaded = torch.load(source, weights_only=True)["state_dict"]["forecaster.prediction_queries"]
    assert not torch.equal(module.forecaster.prediction_queries.detach(), loaded)
