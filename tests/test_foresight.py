"""The DINO-Foresight-style baseline: faithful multi-layer features, an exact PCA, a predictor that routes across
frames and locations and trains, and a DPT head that reads every layer out at the label's size."""

import pytest
import torch

from conftest import TINY, tiny_backbone
from df3.backbone import FrozenViT
from df3.baselines import CopyLast, DPTHead, ForesightForecaster, default_layers

GRID = (4, 6)
SIZE = (4 * 16, 6 * 16)
NPATCH = GRID[0] * GRID[1]


def _forecaster(bb, **kw):
    args = dict(num_context=3, pca_dim=96, depth=2, hidden_dim=48, num_heads=4, dropout=0.0)
    return ForesightForecaster(bb, SIZE, **{**args, **kw})


def _with_output_head(f: ForesightForecaster, seed: int = 0) -> ForesightForecaster:
    """The head starts at zero (as in the public code); give it weights so the forecast depends on the input."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        f.head.weight.copy_(torch.randn(f.head.weight.shape, generator=g) * 0.2)
    return f


def test_default_layers_follow_the_paper():
    assert default_layers(12) == [3, 6, 9, 12]
    assert default_layers(6)[-1] == 6 and len(default_layers(6)) == 4


def test_features_are_the_librarys_intermediate_layers_from_one_walk():
    bb = tiny_backbone("dinov3")
    f = _forecaster(bb)
    frames = torch.randn(2, 3, 3, *SIZE)
    feats = f.features(frames)
    assert f.layers == [1, 2, 3, 4] and feats.shape == (2, 3, NPATCH, 4 * bb.embed_dim)
    with torch.no_grad():
        ref = bb.vit.forward_intermediates(frames.flatten(0, 1), indices=[0, 1, 2, 3], norm=True, output_fmt="NLC",
                                           intermediates_only=True)
    ours = f.split_layers(feats.flatten(0, 1))
    for k in range(4):
        assert (ours[k] - ref[k]).abs().max() < 1e-5
    assert (ours[0] - ours[3]).abs().mean() > 1e-2  # the layers differ, so the check means something


def test_pca_round_trip_is_exact_at_full_dim_and_fitting_beats_a_random_projection():
    bb = tiny_backbone("dinov3")
    feats = _forecaster(bb).features(torch.randn(4, 3, 3, *SIZE))  # 288 vectors of 256 dims
    full = _forecaster(bb, pca_dim=10_000)  # min(pca_dim, 4C) = 256
    assert full.pca.dim == 4 * bb.embed_dim
    full.fit_pca(feats)
    assert bool(full.pca.fitted)
    rec = full.pca.inverse(full.pca.transform(feats))
    assert (rec - feats).abs().max() / feats.abs().max() < 1e-4

    fitted, random = _forecaster(bb, pca_dim=16).fit_pca(feats), _forecaster(bb, pca_dim=16)
    err = {k: (m.pca.inverse(m.pca.transform(feats)) - feats).pow(2).mean() for k, m in
           [("fitted", fitted), ("random", random)]}
    assert err["fitted"] < 0.7 * err["random"]
    comp = fitted.pca.components
    assert torch.allclose(comp @ comp.T, torch.eye(16), atol=1e-4)  # orthonormal: transform(inverse(z)) == z


def test_predictor_routes_across_frames_and_locations_into_the_masked_frame():
    bb = tiny_backbone("dinov3")
    f = _with_output_head(_forecaster(bb)).eval()
    feats = f.features(torch.randn(1, 3, 3, *SIZE))
    with torch.no_grad():
        base = f(feats)
        poked = feats.clone()
        poked[:, 0, 0] += 3.0  # the oldest frame, one patch
        moved = f(poked)
    assert base.shape == (1, NPATCH, 4 * bb.embed_dim)
    diff = (moved - base).abs().amax(-1)[0]  # [hw]
    assert diff[0] > 1e-4  # temporal attention carries frame 0 to the future frame's same location
    assert diff[1:].max() > 1e-4  # and spatial attention spreads it to other locations


def test_baseline_trains_one_step_and_segments_at_the_labels_shape():
    bb = tiny_backbone("dinov3")
    f = _forecaster(bb, dropout=0.1).train()
    head = DPTHead(bb.embed_dim, features=16, out_channels=(8, 16, 32, 32), num_classes=19, patch_size=16)
    clip = torch.randn(2, 4, 3, *SIZE)
    feats = f.features(clip)  # [B, T+1, hw, 4C]
    f.fit_pca(feats.flatten(0, 2).repeat(2, 1))
    context, target = feats[:, :3], feats[:, 3]
    trainable = [p for p in f.parameters() if p.requires_grad]
    assert trainable and not any(p.requires_grad for p in bb.parameters())
    before = {n: p.detach().clone() for n, p in f.named_parameters()}
    opt = torch.optim.AdamW(trainable, lr=1e-3)
    for _ in range(2):  # the zero-initialised head lets gradients past it from the second step on
        loss = f.loss(f(context), target)
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    changed = {n for n, p in f.named_parameters() if not torch.equal(p, before[n])}
    assert "head.weight" in changed and "blocks.0.attn_t.qkv.weight" in changed and "mask_token" in changed
    assert not any(n.startswith("backbone.") for n in changed)
    label = torch.randint(0, 19, (2, *SIZE))
    logits = head(f(context).detach(), f.grid, label.shape[-2:])
    assert logits.shape == (2, 19, *label.shape[-2:])


def test_rollout_feeds_forecasts_back():
    bb = tiny_backbone("dinov3")
    f = _with_output_head(_forecaster(bb)).eval()
    feats = f.features(torch.randn(1, 3, 3, *SIZE))
    with torch.no_grad():
        roll = f.rollout(feats, 2)
        one = f(feats)
        two = f(torch.cat([feats[:, 1:], one[:, None]], 1))
    assert roll.shape == (1, 2, NPATCH, 4 * bb.embed_dim)
    assert torch.allclose(roll[:, 0], one) and torch.allclose(roll[:, 1], two)
    assert not torch.allclose(one, two, atol=1e-4)


def test_dpt_head_reads_every_layer():
    torch.manual_seed(0)
    head = DPTHead(32, features=16, out_channels=(8, 16, 24, 24), num_classes=5, patch_size=16).eval()
    feats = torch.randn(1, NPATCH, 4 * 32)
    with torch.no_grad():
        base = head(feats, GRID, (70, 90))
        assert base.shape == (1, 5, 70, 90)
        for k in range(4):
            poked = feats.clone()
            poked[..., k * 32:(k + 1) * 32] += 1.0
            assert (head(poked, GRID, (70, 90)) - base).abs().max() > 1e-5, f"layer {k} is not read"
    with pytest.raises(ValueError, match="out_channels"):
        DPTHead(32, out_channels=(8, 16, 24))


def test_copy_last_on_tokens_and_multilayer_features():
    ctx = torch.randn(2, 4, 29, 64)
    feats = torch.randn(2, 4, 24, 256)
    assert torch.equal(CopyLast()(ctx), ctx[:, -1]) and torch.equal(CopyLast()(feats), feats[:, -1])
    roll = CopyLast().rollout(ctx, 3)
    assert roll.shape == (2, 3, 29, 64) and torch.equal(roll[:, 2], ctx[:, -1])


def test_baseline_runs_on_meta_and_refuses_wrong_inputs():
    bb = tiny_backbone("dinov3")
    f = _forecaster(bb)
    with pytest.raises(ValueError, match="num_context=3"):
        f(torch.randn(1, 2, NPATCH, 4 * bb.embed_dim))
    with pytest.raises(ValueError, match="layers"):
        _forecaster(bb, layers=[2, 9])
    with torch.device("meta"):
        source, name, kwargs = TINY["dinov3"]
        mf = _forecaster(FrozenViT(source, name, context_layer=2, model_kwargs=kwargs))
        head = DPTHead(bb.embed_dim, features=16, out_channels=(8, 16, 32, 32), patch_size=16)
    frames = torch.empty(1, 3, 3, *SIZE, device="meta")
    out = head(mf(mf.features(frames)), GRID, SIZE)
    assert out.is_meta and out.shape == (1, 19, *SIZE)


class _Items(torch.utils.data.Dataset):
    """Items in the datamodule's layout: T context frames (and one target frame) or one annotated frame, a label."""

    def __init__(self, n: int, T: int = 3, forecasting: bool = True):
        g = torch.Generator().manual_seed(0)
        self.items = [{"frames": torch.randn(T if forecasting else 1, 3, *SIZE, generator=g),
                       "label": torch.randint(0, 19, SIZE, generator=g), "has_label": True} for _ in range(n)]
        for item in self.items if forecasting else []:
            item["target_frames"] = torch.randn(1, 3, *SIZE, generator=g)

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _cfg(stage: dict, train_mode: str, val_sets: list[str]) -> dict:
    source, name, kwargs = TINY["dinov3"]
    return {
        "backbone": {"_target_": "df3.backbone.FrozenViT", "source": source, "name": name, "context_layer": 2,
                     "model_kwargs": kwargs},
        "data": {"image_size": list(SIZE), "val_sets": val_sets, "train_mode": train_mode},
        "window": {"size": None, "stride": None},
        "model": {"_target_": "df3.baselines.foresight.ForesightForecaster", "num_context": 3, "pca_dim": 32,
                  "depth": 1, "hidden_dim": 24, "num_heads": 2},
        "stage": {"pca_batches": 2, **stage, "module": {
            "_target_": f"df3.lit.foresight.{'ForesightHeadModule' if 'dpt' in stage else 'ForesightModule'}",
            "pca_batches": 2, **({"dpt": stage["dpt"]} if "dpt" in stage else {}),
            "optimizer": {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 1e-3, "weight_decay": 0.0},
            "scheduler": {"_target_": "df3.lit.common.warmup_cosine", "_partial_": True, "warmup": 0}}},
    }


def _fit(module, train, val):
    import lightning as L

    loader = lambda d: torch.utils.data.DataLoader(d, batch_size=2)  # noqa: E731
    trainer = L.Trainer(max_steps=2, limit_val_batches=1, num_sanity_val_steps=0, logger=False, accelerator="cpu",
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(module, train_dataloaders=loader(train), val_dataloaders=[loader(val)])
    return trainer


def test_head_step_then_forecasting_step_as_dino_foresight_trains(tmp_path):
    """Step 1 fits the PCA and trains the DPT head on PCA-reconstructed true features of annotated frames, with its own
    checkpoint; step 2 loads both, keeps them frozen, trains the predictor and scores its rows through that head."""
    from df3.lit.build import build_module

    head_cfg = _cfg({"name": "foresight_head", "dpt": {"features": 8, "out_channels": [8, 8, 16, 16]}},
                    "segmentation", ["segmentation"])
    step1 = build_module(head_cfg)
    inputs = []
    step1.head.register_forward_pre_hook(lambda m, args: inputs.append(args[0].detach().clone()))
    before = step1.head.classifier[-1].weight.clone()
    trainer = _fit(step1, _Items(4, forecasting=False), _Items(2, forecasting=False))
    assert bool(step1.pca.fitted) and not torch.equal(step1.head.classifier[-1].weight, before)
    feats = step1.window_features({"frames": _Items(4, forecasting=False)[0]["frames"][None]})[0]
    reconstructed = step1.pca.inverse(step1.pca.transform(feats))
    assert torch.allclose(inputs[0][:1], reconstructed, atol=1e-4)  # the head reads the PCA reconstruction
    assert (reconstructed - feats).abs().max() > 1e-3  # which is not the raw features (pca_dim < 4C)
    trainer.save_checkpoint(tmp_path / "head.ckpt")
    with pytest.raises(ValueError, match="stage=foresight_head trains on annotated frames: expected "
                                         "data.train_mode=segmentation"):
        build_module({**head_cfg, "data": {**head_cfg["data"], "train_mode": "forecasting"}})

    step2 = build_module(_cfg({"name": "foresight", "head_ckpt": str(tmp_path / "head.ckpt")}, "forecasting",
                                 ["eval_short"]))
    assert torch.equal(step2.forecaster.pca.components, step1.pca.components)
    head = {k: v.clone() for k, v in step2.head.state_dict().items()}
    assert all(torch.equal(v, step1.head.state_dict()[k]) for k, v in head.items())
    frozen = {n: p.clone() for n, p in step2.backbone.named_parameters()}
    predictor = step2.forecaster.mask_token.clone()
    _fit(step2, _Items(4), _Items(2))
    assert all(torch.equal(v, step2.head.state_dict()[k]) for k, v in head.items())  # BN statistics included
    assert torch.equal(step2.forecaster.pca.components, step1.pca.components)  # not refitted
    assert not torch.equal(step2.forecaster.mask_token, predictor)
    assert all(torch.equal(p, frozen[n]) for n, p in step2.backbone.named_parameters())
    assert [r["method"] for r in step2.rows] == ["oracle", "copy_last", "foresight"]
    assert all(0.0 <= r["miou"] <= 100.0 for r in step2.rows)

    bad = _cfg({"name": "foresight", "head_ckpt": str(tmp_path / "head.ckpt")}, "forecasting", ["eval_short"])
    bad["model"]["pca_dim"] = 16
    with pytest.raises(ValueError, match=r"model.pca_dim=32, this run has model.pca_dim=16"):
        build_module(bad)
    # the stage group does not pick the model group: a run without model=foresight is told so, before building
    df3_model = {**bad, "model": {"_target_": "df3.forecaster.DF3Forecaster"}}
    with pytest.raises(ValueError, match="stage=foresight trains the DINO-Foresight-style baseline: pass "
                                         "model=foresight"):
        build_module(df3_model)
    with pytest.raises(ValueError, match="stage=foresight_head trains the DINO-Foresight-style baseline"):
        build_module({**head_cfg, "model": df3_model["model"]})


def test_without_a_head_checkpoint_the_baseline_fits_its_pca_and_reports_feature_cosine_only():
    from df3.lit.build import build_module

    module = build_module(_cfg({"name": "foresight"}, "forecasting", ["eval_short"]))
    _fit(module, _Items(4), _Items(2))
    assert bool(module.forecaster.pca.fitted) and module.head is None
    assert [r["method"] for r in module.rows] == ["oracle", "copy_last", "foresight"]
    assert "miou" not in module.rows[1] and -1 <= module.rows[1]["feature_cos"] <= 1  # random frames
