"""Context fusion: warp sign convention, cross-correlation matching and masking, memory, registry, configs, init."""

import pytest
import torch
from omegaconf import OmegaConf
from torch.utils._python_dispatch import TorchDispatchMode

from conftest import tiny_backbone
from df3.config import CONF_DIR
from df3.forecaster import DF3Forecaster
from df3.fusion import FUSIONS, build_fusion
from df3.fusion.prefix import PrefixExtrapolator
from df3.fusion.warp import warp
from df3.fusion.xcorr import XcorrBranch, local_soft_match
from df3.losses import FeatureLoss

FUSION_CONFIGS = sorted((CONF_DIR / "fusion").glob("*.yaml"))




# --- warp ----------------------------------------------------------------------------------------------


def test_constant_flow_of_one_patch_right_moves_the_map_right():
    fmap = torch.randn(2, 8, 5, 7)
    right = torch.zeros(2, 2, 5, 7)
    right[:, 0] = 1.0  # dx = +1
    out = warp(fmap, right)
    assert torch.allclose(out[..., 1:], fmap[..., :-1], atol=1e-6)  # interior: shifted by exactly one cell
    assert torch.allclose(out[..., 0], fmap[..., 0], atol=1e-6)  # the entering column replicates the border
    down = torch.zeros(2, 2, 5, 7)
    down[:, 1] = 2.0  # dy = +2
    assert torch.allclose(warp(fmap, down)[:, :, 2:], fmap[:, :, :-2], atol=1e-6)
    half = torch.zeros(2, 2, 5, 7)
    half[:, 0] = 0.5  # bilinear: halfway between a cell and its left neighbour
    assert torch.allclose(warp(fmap, half)[..., 1:], 0.5 * (fmap[..., 1:] + fmap[..., :-1]), atol=1e-6)
    assert torch.allclose(warp(fmap, torch.zeros(2, 2, 5, 7)), fmap, atol=1e-6)


def test_warp_branch_applies_its_predicted_flow():
    fusion = build_fusion({"name": "warp"}, 16, (4, 6), 1, 4)
    with torch.no_grad():
        fusion.warp.mlp_flow.fc2.bias.copy_(torch.tensor([1.0, 0.0]))
    q = torch.randn(2, 24, 16)
    last = torch.randn(2, 24, 16)
    m_warp = fusion.warp(q, last)  # = warp(f_T, flow) - q at init (MLP_warp's residual starts at zero)
    moved = (m_warp + q).unflatten(1, (4, 6))
    assert torch.allclose(moved[:, :, 1:], last.unflatten(1, (4, 6))[:, :, :-1], atol=1e-5)


# --- cross-correlation -----------------------------------------------------------------------------------


def _shifted_pair(shift, h=12, w=12, c=64, seed=0):
    """f_T and f_{T-1} = f_T shifted: the content moved by ``shift`` = (sy, sx) cells from T-1 to T."""
    g = torch.Generator().manual_seed(seed)
    sy, sx = shift
    big = 10 * torch.randn(1, c, h + 20, w + 20, generator=g)  # high contrast: distinct cells are near-orthogonal
    last = big[:, :, 10:10 + h, 10:10 + w]
    prev = big[:, :, 10 + sy:10 + sy + h, 10 + sx:10 + sx + w]  # prev(y, x) = last(y + sy, x + sx)
    return last, prev


@pytest.mark.parametrize("shift,recovered", [((0, 3), {4}), ((2, -2), {2, 4}), ((1, 1), {1, 2, 4}), ((0, 5), set())])
def test_soft_match_recovers_a_shift_within_the_radius_only(shift, recovered):
    radii = (1, 2, 4)
    last, prev = _shifted_pair(shift)
    branch = XcorrBranch(64, (12, 12), 32, radii, tau=0.01)
    tokens = lambda m: m.flatten(2).transpose(1, 2)  # noqa: E731
    v_hist, offsets = branch.history(tokens(last), tokens(prev))
    v_hist = v_hist.unflatten(2, (12, 12))  # [B, R, h, w, C]
    offsets = offsets.unflatten(1, (12, 12)).unflatten(-1, (len(radii), 2))  # [B, h, w, R, (dx, dy)]
    sy, sx = shift
    # cells whose previous position (y - sy, x - sx) is on the grid (the match can only be found there)
    interior = v_hist[:, :, max(sy, 0):12 + min(sy, 0), max(sx, 0):12 + min(sx, 0)]
    scale = last.norm(dim=1).mean()
    for j, r in enumerate(radii):
        err = interior[:, j].norm(dim=-1).mean() / scale
        if r in recovered:
            assert err < 1e-3, (r, err)
            # where the match was found: (-sx, -sy), so the constant-velocity flow prior is +shift
            found = offsets[:, max(sy, 0):12 + min(sy, 0), max(sx, 0):12 + min(sx, 0), j]
            assert torch.allclose(found, torch.tensor([-sx, -sy], dtype=found.dtype).expand_as(found), atol=1e-3)
        else:
            assert err > 0.5, (r, err)


def test_soft_match_excludes_out_of_grid_neighbours():
    """A constant map matches itself everywhere, corners included, only if outside cells are not in the softmax."""
    const = torch.randn(1, 1, 1, 16).expand(1, 5, 6, 16).contiguous()
    matched, _ = local_soft_match(const, const, (1, 3), torch.tensor([2.0, 2.0]))  # tau = e^2: near-uniform weights
    for m in matched:
        assert torch.allclose(m, const, atol=1e-5)


def test_soft_match_equals_a_dense_reference():
    torch.manual_seed(0)
    h, w, c = 5, 7, 8
    last, prev = torch.randn(2, h, w, c), torch.randn(2, h, w, c)
    radii, log_tau = (1, 3, 8), torch.tensor([0.3, 0.1, 0.5]).log()
    ours, _ = local_soft_match(last, prev, radii, log_tau)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    ys, xs = ys.flatten(), xs.flatten()
    normed = lambda t: torch.nn.functional.normalize(t.flatten(1, 2), dim=-1)  # noqa: E731
    sim = normed(last) @ normed(prev).transpose(1, 2)  # [B, hw, hw]
    for j, r in enumerate(radii):
        window = ((ys[:, None] - ys[None]).abs() <= r) & ((xs[:, None] - xs[None]).abs() <= r)
        weights = (sim / log_tau[j].exp()).masked_fill(~window, float("-inf")).softmax(-1)
        ref = (weights @ prev.flatten(1, 2)).unflatten(1, (h, w))
        assert torch.allclose(ours[j], ref, atol=1e-5), r


class _LargestTensor(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else [out]:
            if isinstance(t, torch.Tensor) and not t._is_view():
                self.largest = max(self.largest, t.numel())
        return out


def test_cross_correlation_is_memory_sane_at_paper_scale():
    """48x48 patches, C=768, radii up to 8: no [hw, hw] and no unfolded [(2r+1)^2, hw, C] tensor is ever made."""
    h = w = 48
    C, R = 768, 8
    with torch.device("meta"):
        log_tau = torch.zeros(4, requires_grad=True)
        last, prev = torch.empty(1, h, w, C), torch.empty(1, h, w, C)
        with _LargestTensor() as probe:
            sum(m.sum() for m in local_soft_match(last, prev, (1, 2, 4, 8), log_tau)[0]).backward()
    assert (h + 2 * R) * (w + 2 * R) * C == probe.largest  # the padded map of frame T-1 is the largest tensor
    assert probe.largest < (h * w) ** 2 and probe.largest < (2 * R + 1) ** 2 * h * w * C / 100


# --- registry, configs, training ---------------------------------------------------------------------------


def test_registry_and_unknown_names():
    assert set(FUSIONS) == {"concat", "attn", "warp", "xcorr", "warp_xcorr"}
    with pytest.raises(ValueError, match=r"fusion.name='flow'.*\['attn', 'concat', 'warp', 'warp_xcorr', 'xcorr'\]"):
        build_fusion({"name": "flow"}, 16, (4, 6), 1, 4)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['radius'\]"):
        build_fusion({"name": "xcorr", "radius": 3}, 16, (4, 6), 1, 4)
    with pytest.raises(ValueError, match="radii"):
        build_fusion({"name": "xcorr", "radii": [0, 2]}, 16, (4, 6), 1, 4)


@pytest.mark.parametrize("shortcut", [True, False], ids=["shortcut", "no_shortcut"])
@pytest.mark.parametrize("path", FUSION_CONFIGS, ids=[p.stem for p in FUSION_CONFIGS])
def test_every_fusion_config_builds_and_trains_one_step(path, shortcut):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):  # as df3-train composes fusion=<file>
        fusion = compose("train", overrides=[f"fusion={path.stem}"]).fusion
    cfg = OmegaConf.merge(fusion, {"shortcut": shortcut})  # fusion.shortcut=false: Table II's reading
    assert cfg.name == path.stem or (cfg.name in FUSIONS and path.stem.startswith(cfg.name + "_"))  # a preset of it
    torch.manual_seed(0)
    bb = tiny_backbone()
    fc = DF3Forecaster(bb, (64, 96), fusion=cfg)
    assert fc.fusion.name == cfg.name
    g = torch.Generator().manual_seed(0)
    ctx, target = torch.randn(2, 4, fc.num_tokens, 64, generator=g), torch.randn(2, fc.num_tokens, 64, generator=g)
    loss_fn = FeatureLoss(bb.num_prefix_tokens)
    opt = torch.optim.AdamW(fc.trainable_parameters(), lr=1e-3)
    before = [p.detach().clone() for p in fc.trainable_parameters()]
    loss0 = loss_fn(fc(ctx), target)["loss"]
    loss0.backward()
    opt.step()
    with torch.no_grad():
        loss1 = loss_fn(fc(ctx), target)["loss"]
    assert loss1 < loss0
    assert all(not torch.equal(b, p) for b, p in zip(before, fc.trainable_parameters()) if p.grad.abs().sum() > 0)


@pytest.mark.parametrize("radii", [[1], [1, 2], [1, 2, 4], [1, 2, 4, 8], [1, 2, 4, 8, 16]])
def test_radius_sweep_overrides_build(radii):
    cfg = OmegaConf.merge(OmegaConf.load(CONF_DIR / "fusion" / "warp_xcorr.yaml"), {"radii": radii})
    fusion = build_fusion(cfg, 16, (4, 6), 1, 4)
    assert fusion.xcorr.radii == tuple(radii) and fusion.xcorr.log_tau.shape == (len(radii),)
    out, _ = fusion(torch.randn(1, 24, 16), torch.randn(1, 1, 16), torch.randn(1, 4, 25, 16))
    assert out.shape == (1, 24, 16)


@pytest.mark.parametrize("name", sorted(FUSIONS))
def test_an_untrained_fusion_forecasts_about_copy_last(name):
    fusion = build_fusion({"name": name}, 16, (4, 6), 2, 4)
    ctx = torch.randn(2, 4, 26, 16)
    q_patch, q_prefix = 0.1 * torch.randn(2, 24, 16), torch.randn(2, 2, 16)
    patch, prefix = fusion(q_patch, q_prefix, ctx)
    assert torch.equal(prefix, ctx[:, -1, :2])  # the extrapolator starts at f_T^pref
    gate = torch.sigmoid(torch.tensor(4.0)) if name in ("warp", "xcorr", "warp_xcorr") else torch.tensor(1.0)
    expected = q_patch + gate * (ctx[:, -1, 2:] - q_patch)  # the residual starts at (f_T - q), gated
    assert torch.allclose(patch, expected, atol=1e-5)


@pytest.mark.parametrize("name", sorted(FUSIONS))
def test_without_the_shortcut_an_untrained_fusion_is_the_queries_not_copy_last(name):
    """fusion.shortcut=false: no f_T - q term and no identity path, so the untrained residual is 0 and the forecast
    is q."""
    fusion = build_fusion({"name": name, "shortcut": False}, 16, (4, 6), 2, 4)
    ctx = torch.randn(2, 4, 26, 16)
    q_patch, q_prefix = torch.randn(2, 24, 16), torch.randn(2, 2, 16)
    patch, prefix = fusion(q_patch, q_prefix, ctx)
    assert torch.equal(prefix, ctx[:, -1, :2])  # the prefix extrapolator is the same in both readings
    assert torch.allclose(patch, q_patch, atol=1e-6)
    assert (patch - ctx[:, -1, 2:]).abs().mean() > 0.5  # far from copy-last
    with_shortcut = build_fusion({"name": name}, 16, (4, 6), 2, 4)
    assert ((with_shortcut(q_patch, q_prefix, ctx)[0] - ctx[:, -1, 2:]).abs().mean()
            < 0.1 * (patch - ctx[:, -1, 2:]).abs().mean())


def test_prefix_extrapolator_can_forecast_constant_velocity():
    ext = PrefixExtrapolator(16, 8)
    with torch.no_grad():
        ext.alpha.fill_(1.0)
    last, prev = torch.randn(2, 3, 16), torch.randn(2, 3, 16)
    assert torch.allclose(ext(torch.randn(2, 3, 16), last, prev), last + (last - prev), atol=1e-6)


def test_flow_from_xcorr_starts_at_the_constant_velocity_prior():
    """With flow_from_xcorr, an untrained MACF warps f_T by the motion seen from T-1 to T (df3's extension)."""
    from df3.fusion import build_fusion

    last, prev = _shifted_pair((0, 1), c=32)  # the content moved one cell right from T-1 to T
    tokens = lambda m: m.flatten(2).transpose(1, 2)  # noqa: E731
    fusion = build_fusion({"name": "warp_xcorr", "radii": [1, 2], "tau": 0.01, "flow_from_xcorr": True}, 32,
                          (12, 12), 0, 4)
    _, offsets = fusion.xcorr(tokens(last), tokens(prev))
    flow = fusion.warp.flow(torch.randn(1, 144, 32), offsets).unflatten(1, (12, 12))
    assert torch.allclose(flow[:, :, 1:], torch.tensor([1.0, 0.0]).expand_as(flow[:, :, 1:]), atol=1e-3)


# --- model.rollout_warp=anchor -------------------------------------------------------------------------------


def test_an_anchored_warp_samples_the_observed_frame_by_the_composed_flow():
    """Two rollout steps of one cell right each: the second warps the observed frame by two cells (composed),
    not the first step's output by one; the anchor keeps the observed frame and the composed flow."""
    from df3.fusion.warp import WarpAnchor

    fusion = build_fusion({"name": "warp"}, 16, (4, 6), 1, 4)
    with torch.no_grad():
        fusion.warp.mlp_flow.fc2.bias.copy_(torch.tensor([1.0, 0.0]))
    q, observed, forecast = torch.randn(2, 24, 16), torch.randn(2, 24, 16), torch.randn(2, 24, 16)
    anchor = WarpAnchor()
    first = fusion.warp(q, observed, anchor=anchor)
    assert torch.allclose(first, fusion.warp(q, observed))  # step 1 is the chained warp
    second = fusion.warp(q, forecast, anchor=anchor)  # step 2's `last` is the forecast: the anchor ignores it
    moved = (second + q).unflatten(1, (4, 6))
    assert torch.allclose(moved[:, :, 2:], observed.unflatten(1, (4, 6))[:, :, :-2], atol=1e-5)
    assert anchor.tokens is observed
    assert torch.allclose(anchor.flow.unflatten(1, (4, 6))[:, :, 2:], torch.tensor([2.0, 0.0]), atol=1e-5)
    with pytest.raises(ValueError, match="fusion 'concat' has no warp branch: a WarpAnchor"):
        build_fusion({"name": "concat"}, 16, (4, 6), 1, 4)(q, q[:, :1], torch.randn(2, 4, 25, 16), anchor=WarpAnchor())
