"""Shared fixtures: tiny random-init backbones whose blocks actually mix tokens.

timm's random init sets every layer scale to 1e-5 (each block is the identity to within 1e-5), which would
let a faithfulness or masking test pass without testing anything. ``mixing`` sets them to 0.5.
"""

import pytest
import torch

from df3.backbone import FrozenViT


@pytest.fixture(autouse=True)
def one_thread():
    """Tests run tiny ops: on a shared 2-core machine two OpenMP threads spin-wait on each other (measured 4-30x
    slower than one). Subprocesses the tests start (the CLIs) keep torch's default."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

TINY = {
    "dinov3": ("timm", "vit_small_patch16_dinov3", dict(embed_dim=64, depth=4, num_heads=2)),
    "dinov2": ("timm", "vit_small_patch14_reg4_dinov2", dict(embed_dim=64, depth=4, num_heads=2,
                                                             dynamic_img_size=True)),
    "hf_dinov3": ("hf", "tiny-hf-dinov3", dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4,
                                               num_attention_heads=2, num_register_tokens=4, patch_size=16)),
}


def mixing(backbone: FrozenViT, value: float = 0.5) -> FrozenViT:
    """Set every layer scale to ``value`` so that each block changes its input."""
    with torch.no_grad():
        for name, p in backbone.named_parameters():
            if any(s in name for s in ("gamma_", "ls1", "ls2", "lambda1", "layer_scale")):
                p.fill_(value)
    return backbone


def tiny_backbone(kind: str = "dinov3", context_layer: int = 2, seed: int = 0) -> FrozenViT:
    source, name, kwargs = TINY[kind]
    torch.manual_seed(seed)
    return mixing(FrozenViT(source, name, context_layer=context_layer, model_kwargs=kwargs))


@pytest.fixture
def backbone() -> FrozenViT:
    return tiny_backbone("dinov3")
