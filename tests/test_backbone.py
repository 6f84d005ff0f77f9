"""The frozen ViT adapter: faithful to the library, frozen, loads checkpoints, refuses bad input."""

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from conftest import TINY, tiny_backbone
from df3.attention import ContextKV, block_forward, context_block, query_block, structured_mask
from df3.backbone import CheckpointMismatchError, FrozenViT
from df3.config import CONF_DIR


def _images(bb, h=4, w=6, b=2):
    p = bb.patch_size
    return torch.randn(b, 3, h * p, w * p)


@pytest.mark.parametrize("kind", ["dinov3", "dinov2", "hf_dinov3"])
def test_walker_reproduces_library_forward(kind):
    bb = tiny_backbone(kind)
    x = _images(bb)
    with torch.no_grad():
        ref = bb.vit.forward_features(x) if bb.source == "timm" else bb.vit(pixel_values=x).last_hidden_state
    ours = bb.forward_features(x)
    assert ours.shape == ref.shape == (2, bb.num_prefix_tokens + 24, bb.embed_dim)
    assert (ours - ref).abs().max() <= 1e-5
    # and the blocks are not the identity, so the comparison means something
    assert (ours - bb.final_norm(bb.embed(x))).abs().mean() > 1e-2


@pytest.mark.parametrize("kind", ["dinov3", "dinov2", "hf_dinov3"])
def test_encode_layout_and_context(kind):
    bb = tiny_backbone(kind)
    frames = torch.randn(2, 3, 3, 4 * bb.patch_size, 6 * bb.patch_size)
    ctx = bb.encode_context(frames)
    assert ctx.shape == (2, 3, bb.num_prefix_tokens + 24, bb.embed_dim)
    assert torch.allclose(ctx[:, 1], bb.encode(frames[:, 1]), atol=1e-6)
    assert bb.grid_size((4 * bb.patch_size, 6 * bb.patch_size)) == (4, 6)
    # encoded frame by frame, equal to one batch of all B*T images
    batched = bb.encode(frames.flatten(0, 1)).unflatten(0, (2, 3))
    torch.testing.assert_close(ctx, batched, rtol=1e-5, atol=1e-6)


def test_masked_tokens_do_not_influence_masked_rows(backbone):
    bb = backbone
    x = _images(bb, b=1)
    grid = (4, 6)
    tokens = bb.encode(x)
    S = tokens.shape[1]
    hidden = torch.arange(S) >= S - 8  # the last 8 tokens are hidden from the first rows
    mask = torch.ones(S, S, dtype=torch.bool)
    mask[:10][:, hidden] = False
    out1 = bb.run_terminal(tokens, grid, attn_mask=mask)
    poked = tokens.clone()
    poked[:, hidden] += 5 * torch.randn_like(poked[:, hidden])
    out2 = bb.run_terminal(poked, grid, attn_mask=mask)
    assert torch.allclose(out1[:, :10], out2[:, :10], atol=1e-5)
    assert (out1[:, 10:] - out2[:, 10:]).abs().max() > 1e-2  # unmasked rows do see the change


@pytest.mark.parametrize("kind", ["dinov3", "dinov2", "hf_dinov3"])
@pytest.mark.parametrize("context_attention", ["joint", "frame"])
def test_two_call_structured_attention_equals_masked_form(kind, context_attention):
    """context rows over context keys + query rows over all keys == one pass with the paper's mask M."""
    bb = tiny_backbone(kind)
    grid, T = (4, 6), 3
    N = bb.num_tokens(grid)
    ctx = bb.encode_context(torch.randn(2, T, 3, 4 * bb.patch_size, 6 * bb.patch_size)).flatten(1, 2)
    queries = bb.add_positions(torch.randn(2, N, bb.embed_dim), bb.positions(grid), grid)
    q_pos, c_pos = bb.positions(grid), bb.positions(grid, T)
    q_rope, c_rope, all_rope = bb.rope(q_pos, grid), bb.rope(c_pos, grid), bb.rope(torch.cat([q_pos, c_pos]), grid)
    mask = structured_mask(N, T * N)
    if context_attention == "frame":  # context tokens additionally see only their own frame
        frame = torch.arange(T).repeat_interleave(N)
        mask[N:, N:] = frame[:, None] == frame[None, :]
    x_masked = torch.cat([queries, ctx], 1)
    q, c = queries, ctx
    for blk in bb.terminal_blocks:
        x_masked = block_forward(blk, x_masked, all_rope, mask)
        c_next, kv = context_block(blk, c, c_rope, T, context_attention)
        q = query_block(blk, q, q_rope, kv)
        c = c_next
    assert torch.allclose(x_masked[:, :N], q, atol=1e-5)
    assert torch.allclose(x_masked[:, N:], c, atol=1e-5)
    assert isinstance(kv, ContextKV)


def test_backbone_is_frozen_and_bit_identical_after_a_step(backbone):
    bb = backbone
    parent = torch.nn.ModuleDict({"backbone": bb, "head": torch.nn.Linear(bb.embed_dim, 1)})
    parent.train()
    assert not bb.training and all(not m.training for m in bb.modules())
    assert all(not p.requires_grad for p in bb.parameters())
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    queries = torch.nn.Parameter(torch.randn(1, bb.num_tokens((4, 6)), bb.embed_dim))
    opt = torch.optim.AdamW([queries, *parent["head"].parameters()], lr=1e-2, weight_decay=0.1)
    ctx = bb.encode(_images(bb, b=1))
    out = bb.run_terminal(torch.cat([queries, ctx], 1), (4, 6), positions=bb.positions((4, 6), 2))
    loss = parent["head"](out).square().mean()
    loss.backward()
    opt.step()
    assert queries.grad is not None and queries.grad.abs().sum() > 0
    for k, v in bb.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_timm_checkpoint_roundtrip_via_config(tmp_path):
    from safetensors.torch import save_file

    src = tiny_backbone("dinov3", seed=3)
    path = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in src.vit.state_dict().items()}, str(path))
    cfg = OmegaConf.load(CONF_DIR / "backbone" / "dinov3_vits16.yaml")
    cfg.checkpoint, cfg.context_layer = str(path), 2
    cfg.model_kwargs = TINY["dinov3"][2]
    loaded = hydra.utils.instantiate(cfg)
    x = _images(src)
    assert torch.equal(loaded.encode(x), src.encode(x))
    # a .pth written with torch.save loads the same way
    pth = tmp_path / "tiny.pth"
    torch.save(src.vit.state_dict(), pth)
    cfg.checkpoint = str(pth)
    assert torch.equal(hydra.utils.instantiate(cfg).forward_features(x), src.forward_features(x))


def test_hf_save_pretrained_roundtrip_via_config(tmp_path):
    src = tiny_backbone("hf_dinov3", seed=4)
    src.vit.save_pretrained(tmp_path / "hf")
    cfg = OmegaConf.load(CONF_DIR / "backbone" / "hf_dinov3_vitb16.yaml")
    cfg.checkpoint, cfg.context_layer, cfg.model_kwargs = str(tmp_path / "hf"), 2, {}
    loaded = hydra.utils.instantiate(cfg)
    x = _images(src)
    assert torch.equal(loaded.forward_features(x), src.forward_features(x))


def test_checkpoint_that_does_not_fit_names_keys(tmp_path):
    from safetensors.torch import save_file

    src = FrozenViT("timm", "vit_small_patch16_dinov3", context_layer=2,
                    model_kwargs=dict(embed_dim=64, depth=4, num_heads=2))
    path = tmp_path / "wide.safetensors"
    save_file({k: v.contiguous() for k, v in src.vit.state_dict().items()}, str(path))
    with pytest.raises(CheckpointMismatchError) as err:
        FrozenViT("timm", "vit_small_patch16_dinov3", checkpoint=str(path), context_layer=2,
                  model_kwargs=dict(embed_dim=96, depth=4, num_heads=2))
    msg = str(err.value)
    assert "wide.safetensors" in msg and "shape mismatches" in msg and "checkpoint (64,) vs model (96,)" in msg
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        FrozenViT("timm", "vit_small_patch16_dinov3", checkpoint=str(tmp_path / "nowhere.pth"))


def test_bad_input_errors():
    with pytest.raises(ValueError, match="vit_base_patch16_dinov3"):
        FrozenViT("timm", "vit_base_patch16_dinov4")
    with pytest.raises(ValueError, match=r"source='torchhub'.*\['hf', 'timm'\]"):
        FrozenViT("torchhub", "vit_base_patch16_dinov3")
    bb = tiny_backbone("dinov3")
    with pytest.raises(ValueError, match="65x96 is not divisible by the patch size 16"):
        bb.encode(torch.randn(1, 3, 65, 96))
    with pytest.raises(ValueError, match="context_layer=4"):
        FrozenViT("timm", "vit_small_patch16_dinov3", context_layer=4, model_kwargs=TINY["dinov3"][2])


def test_every_backbone_config_instantiates_on_meta():
    """Each shipped backbone config builds its model (on the meta device: no memory, no download)."""
    for path in sorted((CONF_DIR / "backbone").glob("*.yaml")):
        cfg = OmegaConf.load(path)
        cfg.checkpoint = None
        with torch.device("meta"):
            bb = hydra.utils.instantiate(cfg)
        assert bb.terminal_blocks and bb.embed_dim > 0, path.name
        assert len(bb.mean) == 3 and len(bb.std) == 3


def test_block_adapters_are_chosen_by_class_not_by_name():
    """A subclass of a supported block walks like its parent; a foreign class that merely shares a supported
    block's name gets the clear TypeError, naming its module and class."""
    from timm.models.vision_transformer import Block as TimmBlock

    from df3.attention import block_ops

    class SubBlock(TimmBlock):
        pass

    sub = SubBlock(dim=16, num_heads=2)
    sub.load_state_dict(TimmBlock(dim=16, num_heads=2).state_dict())
    x = torch.randn(1, 5, 16)
    with torch.no_grad():
        assert torch.allclose(block_forward(sub, x), sub(x), atol=1e-6)

    Block = type("Block", (torch.nn.Module,), {})  # the name timm's ViT block has, but not timm's class
    with pytest.raises(TypeError, match=r"cannot walk a block of type .*Block; supported: timm"):
        block_ops(Block())
    with pytest.raises(TypeError, match="cannot walk a block of type torch.nn.modules.linear.Linear"):
        block_ops(torch.nn.Linear(2, 2))
