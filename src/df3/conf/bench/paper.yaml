# The paper's setting: DINOv3 ViT-B/16 (random init: cost does not depend on the weights), L1 = block 8,
# 768x1536 as two 768x768 windows, T=4 context frames, 100 task queries; the baseline at DINO-Foresight's size.
defaults:
  - bench_schema   # the keys and types (df3.utils.schemas.BenchSchema): a misspelt key fails at composition
  - common
  - _self_

preset: paper
backbone:
  source: timm
  name: vit_base_patch16_dinov3
  checkpoint: null
  context_layer: 8
  model_kwargs: {}
image_size: [768, 1536]
window: [768, 768]
num_context: 4
segmenter: {num_queries: 100}
foresight: {layers: null, pca_dim: 1152, depth: 12, hidden_dim: 1152, num_heads: 8, mlp_ratio: 4.0}
dpt: {features: 256, out_channels: [128, 256, 512, 512]}
repeats: 3
warmup: 1
