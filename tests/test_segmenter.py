"""EoMT-style task queries: they learn, read any L1 tokens, window wide inputs, leave the backbone alone,
mask attention as EoMT does, and run on the meta device."""

import hydra
import pytest
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

import df3.segmenter as segmenter_module
from conftest import tiny_backbone
from df3.attention import block_forward
from df3.config import CONF_DIR
from df3.eval.metrics import SegmentationMetrics
from df3.segmenter import EoMTSegmenter, MaskClassificationLoss, semantic_targets

CLASSES = (0, 2, 10, 13)  # road, building, sky, car




def _seg(bb, image_size=(64, 128), num_queries=16, **kwargs):
    return EoMTSegmenter(
        bb, image_size, num_queries=num_queries, loss=MaskClassificationLoss(num_points=256), **kwargs
    )


def _frames(n=4, H=64, W=128, seed=0):
    """Textured rectangles of 4 classes on a 16-pixel lattice; each class has its own colour and texture."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    colors = torch.tensor([[0.5, 0.5, 0.5], [0.8, 0.3, 0.2], [0.3, 0.5, 0.9], [0.1, 0.8, 0.2]])
    textures = [torch.sin(xx / 2.0), torch.sin(yy / 1.5), torch.sin((xx + yy) / 3.0),
                torch.sign(torch.sin(xx / 1.2) * torch.sin(yy / 1.2))]  # fmt: skip
    images, labels = [], []
    for _ in range(n):
        label = torch.full((H, W), CLASSES[0])
        for k in (1, 2, 3, 1, 3):
            h, w = (
                16 * int(torch.randint(1, 3, (1,), generator=g)),
                16 * int(torch.randint(1, 5, (1,), generator=g)),
            )
            y = 16 * int(torch.randint(0, (H - h) // 16 + 1, (1,), generator=g))
            x = 16 * int(torch.randint(0, (W - w) // 16 + 1, (1,), generator=g))
            label[y : y + h, x : x + w] = CLASSES[k]
        image = sum(
            (label == c) * (colors[k][:, None, None] + 0.3 * textures[k]) for k, c in enumerate(CLASSES)
        )
        image = image + 0.05 * torch.randn(3, H, W, generator=g)
        images.append((image - 0.5) / 0.25)
        labels.append(label)
    return torch.stack(images), torch.stack(labels)


def _pixel_acc_miou(seg, tokens, labels):
    seg.eval()
    with torch.no_grad():
        m = SegmentationMetrics()
        m.update(seg.semantic_logits(tokens, labels.shape[-2:]), labels)
        out = m.compute()
    return out["pixel_acc"].item(), out["miou"].item()


def test_overfits_synthetic_frames():
    """A few hundred CPU steps with masked-attention annealing (1 -> 0) fit 4 frames: > 90% pixel accuracy
    where the majority class covers under 60% of the pixels."""
    torch.manual_seed(0)
    images, labels = _frames()
    assert max((labels == c).float().mean().item() for c in CLASSES) < 0.6
    bb = tiny_backbone()
    seg = _seg(bb)
    tokens = bb.encode(images)
    acc0, _ = _pixel_acc_miou(seg, tokens, labels)
    opt = torch.optim.AdamW([p for p in seg.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    steps = 150
    for step in range(steps):
        seg.train()
        seg.set_mask_annealing(step / steps)
        loss = seg.loss(seg(tokens), labels)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc, miou = _pixel_acc_miou(seg, tokens, labels)
    assert acc0 < 60 and acc > 90, (acc0, acc)
    assert miou > 80


@pytest.mark.parametrize("kind", ["dinov3", "dinov2", "hf_dinov3"])
def test_reads_true_and_forecast_tokens(kind):
    """The same segmenter maps encode(frame) and any tensor of that shape (a forecast) to class maps of the
    label's size; the lean inference path equals the final entry of forward."""
    bb = tiny_backbone(kind)
    p = bb.patch_size
    seg = _seg(bb, image_size=(4 * p, 8 * p)).eval()
    frame = torch.randn(2, 3, 4 * p, 8 * p)
    true = bb.encode(frame)
    forecast = torch.randn_like(true)
    label_size = (8 * p, 16 * p)  # labels may be finer than the segmenter's input
    maps = []
    for tokens in (true, forecast):
        logits = seg.semantic_logits(tokens, label_size)
        assert logits.shape == (2, 19, *label_size)
        cls = logits.argmax(1)
        assert cls.shape == (2, *label_size) and cls.min() >= 0 and cls.max() < 19
        out = seg(tokens)
        assert len(out["mask_logits"]) == len(bb.terminal_blocks) + 1  # deep supervision, last = final
        final = seg.semantic_from_predictions(out["mask_logits"][-1], out["class_logits"][-1])
        assert torch.allclose(F.interpolate(final, size=label_size, mode="bilinear"), logits, atol=1e-6)
        maps.append(logits)
    assert (maps[0] - maps[1]).abs().max() > 1e-4  # the tokens are read, not ignored
    with pytest.raises(ValueError, match=rf"\[B, {bb.num_tokens((4, 8))}, 64\]"):
        seg.semantic_logits(true[:, 1:])


def test_sliding_window_equals_windows_by_hand(backbone):
    """A 2:1 input through segment_logits == each square window encoded and scored by hand, side by side;
    with overlapping windows, the overlaps are averaged."""
    seg = _seg(backbone, image_size=(64, 64)).eval()
    images = torch.randn(2, 3, 64, 128)
    by_hand = [seg.semantic_logits(backbone.encode(images[..., x : x + 64]), (64, 64)) for x in (0, 32, 64)]
    assert (by_hand[0] - by_hand[2]).abs().max() > 1e-4
    expected = torch.cat([by_hand[0], by_hand[2]], -1)
    assert torch.allclose(seg.segment_logits(images), expected, atol=1e-6)
    assert torch.equal(seg.segment(images), expected.argmax(1))
    left, mid, right = by_hand
    overlap = torch.cat([left[..., :32], (left[..., 32:] + mid[..., :32]) / 2,
                         (mid[..., 32:] + right[..., :32]) / 2, right[..., 32:]], -1)  # fmt: skip
    assert torch.allclose(seg.segment_logits(images, stride=(64, 32)), overlap, atol=1e-6)


def test_backbone_is_untouched_while_the_segmenter_trains(backbone):
    """Even with every parameter handed to the optimizer (weight decay on), the backbone stays bit-identical
    and in eval mode; gradients reach the task queries and every head."""
    seg = _seg(backbone)
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    heads_before = {k: v.clone() for k, v in seg.named_parameters() if not k.startswith("backbone.")}
    opt = torch.optim.AdamW(seg.parameters(), lr=1e-2, weight_decay=0.1)
    images, labels = _frames(n=2)
    seg.train()
    assert not backbone.training
    for _ in range(3):
        seg.set_mask_annealing(0.2)
        loss = seg.loss(seg(backbone.encode(images)), labels)["loss"]
        opt.zero_grad()
        loss.backward()
        for name in ("task_queries", "class_head.weight", "mask_head.4.weight", "upscale.0.conv1.weight"):
            assert seg.get_parameter(name).grad.abs().sum() > 0, name
        assert all(p.grad is None for p in backbone.parameters())
        opt.step()
    after = backbone.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    assert all(not torch.equal(heads_before[k], v) for k, v in seg.named_parameters() if k in heads_before)


def _record_blocks(monkeypatch):
    calls = []

    def spy(block, x, rope=None, attn_mask=None):
        calls.append((block, x.detach().clone(), rope, attn_mask))
        return block_forward(block, x, rope, attn_mask)

    monkeypatch.setattr(segmenter_module, "block_forward", spy)
    return calls


def test_masked_attention_hides_patches_outside_each_querys_mask(backbone, monkeypatch):
    """At annealing progress 0 every terminal block restricts query -> patch attention to the patches where
    the block's intermediate mask logit (at the patch grid) is > 0; masked-out patches cannot reach it."""
    torch.manual_seed(0)
    seg = _seg(backbone)
    Q, n_pre, grid = seg.num_queries, backbone.num_prefix_tokens, seg.grid
    seg.train()
    seg.set_mask_annealing(0.0)
    assert seg.attn_mask_probs == (1.0, 1.0)
    calls = _record_blocks(monkeypatch)
    out = seg(backbone.encode(torch.randn(2, 3, 64, 128)))
    assert len(calls) == len(backbone.terminal_blocks) == len(out["mask_logits"]) - 1
    for (_, _, _, mask), mask_logits in zip(calls, out["mask_logits"]):
        inside = (F.interpolate(mask_logits, size=grid, mode="bilinear") > 0).flatten(2)
        assert mask.shape == (2, 1, Q + n_pre + 32, Q + n_pre + 32)
        assert torch.equal(mask[:, 0, :Q, Q + n_pre :], inside)
        assert mask[:, 0, :Q, : Q + n_pre].all() and mask[:, 0, Q:].all()
        assert 0.05 < inside.float().mean() < 0.95  # the masks do hide something and show something

    block, x, rope, mask = calls[0]
    b, q = 0, int(torch.nonzero(~mask[0, 0, :Q, Q + n_pre :].all(-1))[0])
    hidden = torch.nonzero(~mask[b, 0, q, Q + n_pre :])[:, 0] + Q + n_pre
    poked = x.clone()
    poked[b, hidden] += 10 * torch.randn(len(hidden), x.shape[-1])
    with torch.no_grad():
        same = block_forward(block, x, rope, mask)[b, q] - block_forward(block, poked, rope, mask)[b, q]
        plain = block_forward(block, x, rope)[b, q] - block_forward(block, poked, rope)[b, q]
    assert same.abs().max() < 1e-6  # exactly unseen ...
    assert plain.abs().max() > 1e-4  # ... while without the mask the same poke reaches the query


def test_mask_annealing_schedule_and_plain_path(backbone, monkeypatch):
    """EoMT's staggered polynomial schedule; at progress 1 and in eval, plain block_forward everywhere."""
    seg = _seg(backbone)
    probs = []
    for p in torch.linspace(0, 1, 21).tolist():
        seg.set_mask_annealing(p)
        probs.append(seg.attn_mask_probs)
    assert probs[0] == (1.0, 1.0) and probs[-1] == (0.0, 0.0)
    for k in range(2):
        column = [pr[k] for pr in probs]
        assert all(a >= b for a, b in zip(column, column[1:]))
    assert seg.mask_annealing_start == (0.25, 0.5) and seg.mask_annealing_end == (0.5, 0.75)
    seg.set_mask_annealing(0.5)
    assert seg.attn_mask_probs[0] == 0.0 and seg.attn_mask_probs[1] == 1.0  # the first block anneals first
    seg.set_mask_annealing(0.375)
    assert seg.attn_mask_probs[0] == pytest.approx(0.5**0.9)

    tokens = backbone.encode(torch.randn(1, 3, 64, 128))
    calls = _record_blocks(monkeypatch)
    seg.train()
    seg.set_mask_annealing(1.0)
    trained_plain = seg.semantic_logits(tokens)
    seg.eval()
    seg.set_mask_annealing(0.0)
    eval_plain = seg.semantic_logits(tokens)
    assert all(mask is None for *_, mask in calls) and len(calls) == 4
    assert torch.allclose(trained_plain, eval_plain, atol=1e-6)
    seg.train()
    masked = seg.semantic_logits(tokens)
    assert calls[-1][-1] is not None and (masked - eval_plain).abs().max() > 1e-4
    with pytest.raises(ValueError, match="mask_annealing_start"):
        _seg(backbone, mask_annealing_start=[0.1], mask_annealing_end=[0.2])


def test_loss_skips_unlabelled_images_and_is_finite():
    """An all-ignore image adds nothing (same loss as without it); an all-ignore batch gives a zero loss that
    still backpropagates; targets are one binary mask per class present."""
    bb = tiny_backbone()
    seg = _seg(bb)
    images, labels = _frames(n=2)
    targets = semantic_targets(labels[:1], 19)
    assert targets[0]["labels"].tolist() == sorted(torch.unique(labels[0]).tolist())
    assert torch.equal(targets[0]["masks"].sum(0), torch.ones(64, 128, dtype=torch.long))
    unlabelled = labels.clone()
    unlabelled[1] = 255
    seg.train()
    out = seg(bb.encode(images))
    torch.manual_seed(1)
    with_ignored = seg.loss(out, unlabelled)
    torch.manual_seed(1)
    alone = seg.loss({k: [v[:1] for v in vs] for k, vs in out.items()}, labels[:1])
    assert torch.isfinite(with_ignored["loss"]) and torch.allclose(with_ignored["loss"], alone["loss"])
    assert {"loss_mask", "loss_dice", "loss_cross_entropy", "loss_mask_block_0", "loss_dice_block_1"} <= set(
        alone
    )
    empty = seg.loss(out, torch.full_like(labels, 255))
    assert empty["loss"].item() == 0.0
    empty["loss"].backward()
    assert seg.task_queries.grad is not None
    with pytest.raises(ValueError, match="class ids"):
        semantic_targets(torch.full((1, 4, 4), 19), 19)


def test_without_masked_attention_one_prediction_and_a_default_loss_on_demand():
    """masked_attn=False: only the final prediction. Without a loss given, EoMT's default is built when first
    needed (inference never builds it)."""
    seg = EoMTSegmenter(tiny_backbone(), (64, 128), num_queries=16, masked_attn=False).train()
    out = seg(torch.randn(2, seg.backbone.num_tokens(seg.grid), 64))
    assert len(out["mask_logits"]) == len(out["class_logits"]) == 1
    assert out["mask_logits"][0].shape == (2, 16, 16, 32) and out["class_logits"][0].shape == (2, 16, 20)
    assert seg.criterion is None
    assert torch.isfinite(seg.loss(out, torch.randint(0, 19, (2, 64, 128)))["loss"])
    assert seg.criterion.m2f.num_points == 12544 and seg.criterion.num_classes == 19


def test_flops_on_meta_device():
    """semantic_logits, segment and the masked training forward run on meta tensors; FlopCounterMode counts
    the same FLOPs there as on the CPU."""
    bb = tiny_backbone()
    seg = _seg(bb).eval()
    N = bb.num_tokens(seg.grid)
    counts = []
    for device in ("cpu", "meta"):
        seg = seg.to(device)
        tokens = torch.randn(1, N, 64, device=device)
        # the CPU's fused attention kernel has no FLOP formula; its math kernel is counted like meta's
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
            logits = seg.semantic_logits(tokens, (64, 128))
        assert logits.shape == (1, 19, 64, 128) and logits.device.type == device
        counts.append(counter.get_total_flops())
    assert counts[0] == counts[1] > 0
    assert seg.segment(torch.empty(1, 3, 64, 256, device="meta")).shape == (1, 64, 256)
    seg.train()
    seg.set_mask_annealing(0.3)
    out = seg(torch.empty(2, N, 64, device="meta"))
    assert out["mask_logits"][0].device.type == "meta" and len(out["mask_logits"]) == 3


def test_config_instantiates():
    cfg = OmegaConf.load(CONF_DIR / "segmenter" / "eomt.yaml")
    bb = tiny_backbone()
    seg = hydra.utils.instantiate(cfg, backbone=bb, image_size=[64, 128], num_queries=8)
    assert isinstance(seg, EoMTSegmenter) and seg.backbone is bb
    assert (seg.num_classes, seg.num_queries, seg.masked_attn, seg.image_size) == (19, 8, True, (64, 128))
    assert isinstance(seg.criterion, MaskClassificationLoss) and seg.criterion.m2f.num_points == 12544
    assert seg.criterion.weights == {"loss_cross_entropy": 2.0, "loss_mask": 5.0, "loss_dice": 5.0}
    assert seg.criterion.m2f.empty_weight[-1].item() == pytest.approx(0.1)
    assert len(seg.upscale) == 2
