"""df3.lit.build: each stage's LightningModule is built from its ``stage.module`` node with its parts handed in."""

from __future__ import annotations

import pytest
import torch
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError

from df3.lit.build import build_module
from df3.lit.common import warmup_cosine
from df3.utils.cfg import plain
from test_pipeline import TINY, compose_train


def test_the_forecasting_module_gets_its_parts_and_the_optimiser_and_scheduler_as_partials():
    cfg = plain(compose_train(["stage=forecasting", *TINY, "schedule.forecasting.lr=0.002", "fusion=xcorr",
                               "paths.output_dir=/tmp/x"]))
    module = build_module(cfg)
    # the parts, each from its own group, on one shared frozen backbone
    assert type(module.forecaster.fusion).__name__ == "XcorrFusion" and module.forecaster.backbone is module.backbone
    assert module.loss.lambda_nce == cfg["loss"]["lambda_nce"] and module.segmenter is None
    assert module.run_config["stage"]["module"] == cfg["stage"]["module"]  # the checkpoint keeps the node
    # the partials: AdamW at the schedule's rate; the scheduler learns the run's total steps when it is called
    params = list(module.parameters_to_train())
    opt = module.make_optimizer(params)
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["lr"] == 0.002 and opt.defaults["weight_decay"] == 0.05
    sched = module.make_scheduler(opt, total_steps=100)
    rates = []
    for _ in range(100):
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert rates[0] == pytest.approx(0.002 / 6) and max(rates) == pytest.approx(0.002) == rates[5]  # 5 % warm-up
    assert rates[-1] < 1e-5


def test_the_segmentation_module_trains_a_segmenter_on_the_shared_backbone():
    cfg = plain(compose_train(["stage=segmentation", *TINY, "stage.feature_cache=true", "paths.output_dir=/tmp/x"]))
    module = build_module(cfg)
    assert module.segmenter.backbone is module.backbone and module.cache is not None
    trained = {id(p) for p in module.parameters_to_train() if p.requires_grad}  # what configure_optimizers takes
    assert trained and not trained & {id(p) for p in module.backbone.parameters()}


def test_the_module_node_is_typed_and_a_module_without_one_is_named():
    with pytest.raises((ConfigCompositionException, ConfigKeyError), match="feature_cahce"):
        compose_train(["stage=forecasting", "stage.module.feature_cahce=true", "paths.output_dir=/tmp/x"])
    cfg = plain(compose_train(["stage=forecasting", *TINY, "paths.output_dir=/tmp/x"]))
    cfg["stage"]["module"] = "df3.lit.forecasting.ForecastingModule"
    with pytest.raises(ValueError, match="stage.module='df3.lit.forecasting.ForecastingModule': expected a node"):
        build_module(cfg)
    with pytest.raises(ValueError, match="stage=forecasting trains DF³: pass model=df3"):
        build_module(plain(compose_train(["stage=forecasting", "model=foresight", *TINY, "paths.output_dir=/tmp/x"])))


def test_warmup_cosine_takes_a_share_or_a_step_count():
    for warmup, peak in ((0.1, 10), (3, 3)):
        opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        sched = warmup_cosine(opt, total_steps=100, warmup=warmup)
        rates = []
        for _ in range(100):
            rates.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert rates.index(max(rates)) == peak and rates[peak] == pytest.approx(1.0)


def test_the_context_cache_gives_the_same_training_step_and_is_checked(tmp_path):
    """stage.context_cache: each context frame's keys/values computed once; the step's loss and gradients are those
    of the uncached step, bit for bit, and from the second pass on no context frame is encoded again."""
    from df3.lit.common import build_datamodule

    base = ["stage=forecasting", *TINY, f"paths.data_dir={tmp_path}", "paths.output_dir=/tmp/x",
            "data.augment=false", "stage.feature_cache=true", "model.context_attention=frame"]
    modules = {}
    for cached in (False, True):
        torch.manual_seed(0)
        modules[cached] = build_module(plain(compose_train([*base, f"stage.context_cache={cached}"])))
        modules[cached].log_dict = modules[cached].log = lambda *a, **k: None  # no Trainer attached
    dm = build_datamodule(plain(compose_train(base)), modules[False].backbone)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    for _ in range(2):
        losses, grads = [], []
        for m in modules.values():
            m.zero_grad()
            loss = m.training_step(batch, 0)
            loss.backward()
            losses.append(loss)
            grads.append(torch.cat([p.grad.flatten() for p in m.parameters_to_train() if p.grad is not None]))
        assert torch.equal(losses[0], losses[1]) and torch.equal(grads[0], grads[1])
    cache = modules[True].context_cache
    assert cache.misses == batch["frames"].shape[0] * batch["frames"].shape[1] == cache.hits
    with pytest.raises(ValueError, match="stage.context_cache=true .* model.context_attention=frame \\(got 'joint'\\)"):
        build_module(plain(compose_train([*base, "stage.context_cache=true", "model.context_attention=joint"])))
