"""The DF³ forecaster: structured attention, frozen backbone, rollout, every-step supervision, meta device, learning."""

import hydra
import pytest
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf
from torch.utils.flop_counter import FlopCounterMode

from conftest import tiny_backbone
from df3.config import CONF_DIR
from df3.forecaster import DF3Forecaster
from df3.fusion import FUSIONS
from df3.losses import FeatureLoss

IMAGE = (64, 96)  # tiny backbone, patch 16 -> grid 4 x 6




def randomise(module: torch.nn.Module, std: float = 0.2, seed: int = 0) -> torch.nn.Module:
    """Random fusion weights (no zero-init layers, gates half open), so the queries shape the forecast."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(std * torch.randn(p.shape, generator=g))
    return module


def forecaster(context_attention="joint", fusion=None, kind="dinov3", seed=0) -> DF3Forecaster:
    torch.manual_seed(seed)
    bb = tiny_backbone(kind)
    image = (4 * bb.patch_size, 6 * bb.patch_size)
    fc = DF3Forecaster(bb, image, fusion=fusion, context_attention=context_attention)
    randomise(fc.fusion, seed=seed)
    return fc


def context_of(fc: DF3Forecaster, batch=2, frames=None, seed=1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, frames or fc.num_context, fc.num_tokens, fc.backbone.embed_dim, generator=g)


@pytest.mark.parametrize("context_attention", ["joint", "frame"])
def test_context_is_blind_to_the_queries(context_attention):
    fc = forecaster(context_attention)
    bb, grid, T = fc.backbone, fc.grid, fc.num_context
    ctx = context_of(fc)
    q1, states1 = fc.structured_pass(ctx, keep_context_states=True)
    with torch.no_grad():
        fc.prediction_queries.normal_(0, 3.0)
    q2, states2 = fc.structured_pass(ctx, keep_context_states=True)
    assert len(states1) == len(bb.terminal_blocks)
    for s1, s2 in zip(states1, states2):
        assert torch.equal(s1, s2)  # whatever Q_pred holds
    assert (q1 - q2).abs().max() > 1e-2  # while the queries themselves do change
    # and the context states are those of the context alone through the terminal blocks
    for i, s in enumerate(states1):
        blocks = bb.terminal_blocks[: i + 1]
        if context_attention == "joint":
            ref = bb.run_blocks(blocks, ctx.flatten(1, 2), grid, positions=bb.positions(grid, T))
        else:
            ref = torch.cat([bb.run_blocks(blocks, ctx[:, t], grid) for t in range(T)], 1)
        assert torch.allclose(s, ref, atol=1e-5), f"block {i}"
    # joint: a frame's states depend on the other frames; frame: they do not
    poked = ctx.clone()
    poked[:, 0] += torch.randn_like(poked[:, 0])
    _, states3 = fc.structured_pass(poked, keep_context_states=True)
    n = fc.num_tokens
    other = (states3[-1][:, n:] - states1[-1][:, n:]).abs().max()
    assert (other > 1e-5) if context_attention == "joint" else (other == 0)


def test_causal_context_sees_only_earlier_frames():
    """context_attention=causal: frame j's context states depend on frames <= j only (train and eval alike)."""
    fc = forecaster("causal")
    ctx, n = context_of(fc), fc.num_tokens
    _, base = fc.structured_pass(ctx, keep_context_states=True)
    poked = ctx.clone()
    poked[:, -1] += torch.randn_like(poked[:, -1])
    _, later = fc.structured_pass(poked, keep_context_states=True)
    assert torch.equal(later[-1][:, :-n], base[-1][:, :-n])  # the earlier frames never see the last one
    poked = ctx.clone()
    poked[:, 0] += torch.randn_like(poked[:, 0])
    _, earlier = fc.structured_pass(poked, keep_context_states=True)
    assert (earlier[-1][:, -n:] - base[-1][:, -n:]).abs().max() > 1e-5  # the last frame sees the first


@pytest.mark.parametrize("kind", ["dinov3", "dinov2", "hf_dinov3"])
def test_queries_see_every_context_frame(kind):
    fc = forecaster(kind=kind)
    ctx = context_of(fc)
    base = fc(ctx)
    for t in range(fc.num_context):
        poked = ctx.clone()
        poked[:, t] += torch.randn_like(poked[:, t])
        assert (fc(poked) - base).abs().max() > 1e-5, f"frame {t} is not seen"


def test_gradients_reach_queries_and_fusion_but_not_the_backbone():
    torch.manual_seed(0)
    fc = DF3Forecaster(tiny_backbone(), IMAGE)  # the real init: zero-init layers, open gates
    bb = fc.backbone
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    opt = torch.optim.AdamW(fc.trainable_parameters(), lr=1e-2, weight_decay=0.1)
    assert {id(p) for p in fc.trainable_parameters()}.isdisjoint(id(p) for p in bb.parameters())
    loss_fn = FeatureLoss(bb.num_prefix_tokens)
    ctx, target = context_of(fc), context_of(fc, frames=1, seed=2)[:, 0]
    for _ in range(2):  # after one step the zero-initialised last layers are no longer zero: all grads flow
        opt.zero_grad()
        loss_fn(fc(ctx), target)["loss"].backward()
        opt.step()
    assert fc.prediction_queries.grad.abs().sum() > 0
    for name, p in fc.fusion.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in bb.parameters())
    for k, v in bb.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_rollout_is_autoregressive_and_leaves_its_input_alone():
    fc = forecaster()
    ctx = context_of(fc)
    keep = ctx.clone()
    with torch.no_grad():
        out = fc.rollout(ctx, 3)
        assert out.shape == (2, 3, fc.num_tokens, fc.backbone.embed_dim)
        assert torch.equal(ctx, keep)
        f1 = fc(ctx)
        f2 = fc(torch.cat([ctx[:, 1:], f1[:, None]], 1))
    assert torch.allclose(out[:, 0], f1, atol=1e-5)
    assert torch.allclose(out[:, 1], f2, atol=1e-5)


def test_an_anchored_rollout_warps_the_observed_frame_and_equals_chain_at_t1():
    """model.rollout_warp=anchor: the same weights give the same first step; later steps differ from the chained
    rollout only in what the warp samples (the observed f_T, by the composed flow)."""
    from df3.fusion.warp import WarpAnchor

    chain = forecaster(fusion={"name": "warp_xcorr", "radii": [1, 2], "flow_from_xcorr": True})
    anchored = forecaster(fusion={"name": "warp_xcorr", "radii": [1, 2], "flow_from_xcorr": True})
    anchored.rollout_warp = "anchor"
    ctx = context_of(chain)
    with torch.no_grad():
        a, c = anchored.rollout(ctx, 3), chain.rollout(ctx, 3)
        assert torch.allclose(a[:, 0], c[:, 0], atol=1e-6) and not torch.allclose(a[:, 1], c[:, 1], atol=1e-3)
        # step 2 by hand: the chained model's pass on [context[1:], step 1], its warp given the rollout's anchor
        anchor = WarpAnchor()
        anchored.fusion.warp(*_warp_inputs(anchored, ctx), anchor=anchor)  # step 1 fills the anchor
        second = torch.cat([ctx[:, 1:], a[:, :1]], 1)
        q, _ = anchored.structured_pass(second)
        by_hand = anchored.readout(q, second, anchor=anchor)
    assert torch.allclose(by_hand, a[:, 1], atol=1e-5)
    concat = DF3Forecaster(chain.backbone, chain.image_size, fusion={"name": "concat"}, rollout_warp="anchor")
    assert concat.new_anchor() is None  # no warp branch, nothing to anchor: the chained rollout
    with pytest.raises(ValueError, match="model.rollout_warp='last'"):
        DF3Forecaster(chain.backbone, chain.image_size, rollout_warp="last")


def _warp_inputs(fc: DF3Forecaster, ctx: torch.Tensor) -> tuple:
    """What step 1's warp branch reads from a context: (queries' patch outputs, f_T patches, match offsets)."""
    q, _ = fc.structured_pass(ctx)
    P = fc.num_prefix
    frames = ctx[:, :, P:]
    return q[:, P:], frames[:, -1], fc.fusion.xcorr(frames[:, -1], frames[:, -2])[1]


@pytest.mark.parametrize("context_attention", ["joint", "frame", "causal"])
def test_forward_all_is_causal_and_exact_in_frame_and_causal_mode(context_attention):
    fc = forecaster(context_attention)
    T = fc.num_context
    frames = context_of(fc, frames=T + 1)
    with torch.no_grad():
        pred, true = fc.forward_all(frames)
        assert pred.shape == true.shape == (2, T, fc.num_tokens, fc.backbone.embed_dim)
        assert torch.equal(true, frames[:, 1:])
        last = fc(frames[:, :T])
        if context_attention in ("frame", "causal"):  # trained as evaluated
            assert torch.allclose(pred[:, -1], last, atol=1e-5)
        else:  # frame-causal context rows in training, joint in forward: frame 0 no longer sees frames 1..T-1
            assert (pred[:, -1] - last).abs().max() > 1e-5
        for t in range(T - 1):  # step t forecasts frame t+1 from frames <= t: later frames are invisible
            poked = frames.clone()
            poked[:, t + 1:] += torch.randn_like(poked[:, t + 1:])
            pred2, _ = fc.forward_all(poked)
            assert torch.allclose(pred2[:, : t + 1], pred[:, : t + 1], atol=1e-5), t
            assert (pred2[:, t + 1] - pred[:, t + 1]).abs().max() > 1e-3


@pytest.mark.parametrize("context_attention,fusion", [("joint", name) for name in sorted(FUSIONS)]
                         + [("frame", "warp_xcorr")])
def test_runs_on_the_meta_device_and_counts_flops(context_attention, fusion):
    with torch.device("meta"):
        fc = DF3Forecaster(tiny_backbone(), IMAGE, fusion={"name": fusion}, context_attention=context_attention)
        ctx = torch.empty(1, fc.num_context, fc.num_tokens, fc.backbone.embed_dim)
        with FlopCounterMode(display=False) as counter:
            out = fc(ctx)
        assert out.device.type == "meta" and out.shape == (1, fc.num_tokens, fc.backbone.embed_dim)
        assert counter.get_total_flops() > 0
        with FlopCounterMode(display=False) as counter_all:
            pred, _ = fc.forward_all(torch.empty(1, fc.num_context + 1, *ctx.shape[2:]))
        assert pred.device.type == "meta"
        assert counter.get_total_flops() < counter_all.get_total_flops() < fc.num_context * counter.get_total_flops()


def test_model_config_instantiates_with_backbone_and_fusion():
    cfg = OmegaConf.load(CONF_DIR / "model" / "df3.yaml")
    assert cfg._get_node("num_context")._value() == "${data.num_context}"  # stated once, by the data group
    cfg.num_context = 4
    fusion = OmegaConf.load(CONF_DIR / "fusion" / "warp_xcorr.yaml")
    bb = tiny_backbone()
    fc = hydra.utils.instantiate(cfg, backbone=bb, image_size=list(IMAGE), fusion=fusion, _convert_="all")
    assert isinstance(fc, DF3Forecaster) and fc.backbone is bb
    assert fc.num_context == 4 and fc.context_attention == "joint" and fc.fusion.name == "warp_xcorr"
    assert fc.prediction_queries.shape == (bb.num_tokens((4, 6)), bb.embed_dim)
    assert fc.fusion.xcorr.radii == (1, 2, 4, 8)
    assert 0 < fc.num_trainable_parameters() == sum(p.numel() for p in fc.trainable_parameters())


def test_structured_pass_runs_block_by_block_and_matches_the_cached_form(monkeypatch):
    """forward interleaves each terminal block's context rows with its query rows (one block's keys/values held
    at a time) and equals the query pass over every block's keys/values computed first."""
    fc = forecaster("joint")
    ctx = context_of(fc)
    calls = []
    for name in ("_context_block", "_context_kv", "_query_block"):
        fn = getattr(fc, name)
        monkeypatch.setattr(fc, name, lambda *a, fn=fn, name=name: calls.append(name) or fn(*a))
    with torch.no_grad():
        out = fc(ctx)
        n = len(fc.backbone.terminal_blocks)
        assert calls == ["_context_block", "_query_block"] * (n - 1) + ["_context_kv", "_query_block"]
        kvs, _ = fc.context_pass(ctx.flatten(1, 2), fc.num_context, "joint")  # all blocks' keys/values first
        torch.testing.assert_close(out, fc.readout(fc.query_pass(kvs, ctx.shape[0]), ctx))


def test_compiled_terminal_passes_give_the_same_forecast():
    """model.compile: the terminal-block passes through torch.compile (backend eager here: the graph capture,
    no code generation) give the same forecast; a bad value names the key."""
    fc = forecaster("joint")
    compiled = DF3Forecaster(fc.backbone, fc.image_size, fusion=None, compile={"backend": "eager"})
    compiled.load_state_dict(fc.state_dict())
    ctx = context_of(fc)
    with torch.no_grad():
        torch.testing.assert_close(compiled(ctx), fc(ctx))
    with pytest.raises(ValueError, match="model.compile='yes'"):
        DF3Forecaster(fc.backbone, fc.image_size, compile="yes")


def test_bad_input_errors():
    fc = forecaster()
    with pytest.raises(ValueError, match=r"T=3 frames, expected 4"):
        fc(context_of(fc, frames=3))
    with pytest.raises(ValueError, match=r"N=30 tokens.*image_size=\(64, 96\)"):
        fc(torch.randn(1, 4, 30, 64))
    with pytest.raises(ValueError, match=r"model.context_attention='local'; expected one of"):
        DF3Forecaster(fc.backbone, IMAGE, context_attention="local")
    with pytest.raises(ValueError, match="num_context=1"):
        DF3Forecaster(fc.backbone, IMAGE, num_context=1)
    with pytest.raises(ValueError, match="not divisible by the patch size"):
        DF3Forecaster(fc.backbone, (60, 96))


# --------------------------------------------------------------------------------------------------------
# Learning: a synthetic L1 sequence whose patch map moves one cell to the right per frame.
# --------------------------------------------------------------------------------------------------------


def moving_sequence(bb, batch, T, grid, gen) -> torch.Tensor:
    """[B, T+1, N, C]: smooth random textures sliding right by one cell per frame; prefix drifting linearly."""
    h, w = grid
    C, P = bb.embed_dim, bb.num_prefix_tokens
    tex = F.avg_pool2d(torch.randn(batch, C, h + 4, w + T + 5, generator=gen), 3, 1, 1)
    tex = tex / tex.std()
    frames = [tex[:, :, 2:2 + h, T + 1 - t: T + 1 - t + w] for t in range(T + 1)]
    start, drift = torch.randn(batch, P, C, generator=gen), 0.3 * torch.randn(batch, P, C, generator=gen)
    return torch.stack([torch.cat([start + t * drift, f.flatten(2).transpose(1, 2)], 1)
                        for t, f in enumerate(frames)], 1)


def test_learns_to_beat_copy_last_on_a_moving_pattern():
    torch.manual_seed(0)
    bb = tiny_backbone()
    fc = DF3Forecaster(bb, (64, 128), fusion={"name": "warp_xcorr", "radii": [1, 2]})
    P, T = bb.num_prefix_tokens, fc.num_context
    loss_fn = FeatureLoss(P)
    opt = torch.optim.AdamW(fc.trainable_parameters(), lr=1e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(1)
    held_out = moving_sequence(bb, 16, T, fc.grid, torch.Generator().manual_seed(99))

    def cosine(pred, true):
        return F.cosine_similarity(pred[:, P:], true[:, P:], dim=-1).mean().item()

    copy_last = cosine(held_out[:, T - 1], held_out[:, T])
    with torch.no_grad():
        assert cosine(fc(held_out[:, :T]), held_out[:, T]) == pytest.approx(copy_last, abs=0.02)  # untrained
    for _ in range(120):
        seq = moving_sequence(bb, 8, T, fc.grid, gen)
        opt.zero_grad()
        loss_fn(fc(seq[:, :T]), seq[:, T])["loss"].backward()
        opt.step()
    with torch.no_grad():
        forecast = fc(held_out[:, :T])
        flow = fc.fusion.warp.flow(fc.structured_pass(held_out[:, :T])[0][:, P:]).mean((0, 1))
    assert cosine(forecast, held_out[:, T]) > copy_last + 0.15, (cosine(forecast, held_out[:, T]), copy_last)
    assert 0.5 < flow[0] < 1.5 and abs(flow[1]) < 0.25  # it learned the motion: one patch right
