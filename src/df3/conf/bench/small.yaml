# The embedded default's size: a DINOv3-architecture ViT 192 wide, 6 blocks, L1 = block 3 (random init is fine
# for cost), 128x256 as two 128x128 windows. The baseline is scaled with the backbone width (192/768 of the
# paper's hidden size, PCA and DPT widths; the same depth and heads).
defaults:
  - bench_schema   # the keys and types (df3.utils.schemas.BenchSchema): a misspelt key fails at composition
  - common
  - _self_

preset: small
backbone:
  source: timm
  name: vit_small_patch16_dinov3
  checkpoint: null
  context_layer: 3
  model_kwargs: {embed_dim: 192, depth: 6, num_heads: 3}
image_size: [128, 256]
window: [128, 128]
num_context: 4
segmenter: {num_queries: 100}
foresight: {layers: null, pca_dim: 288, depth: 12, hidden_dim: 288, num_heads: 8, mlp_ratio: 4.0}
dpt: {features: 64, out_channels: [32, 64, 128, 128]}
repeats: 5
warmup: 1
