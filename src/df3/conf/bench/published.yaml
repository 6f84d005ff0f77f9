# DF³ in the paper's setting (bench=paper) beside the DINO-Foresight-style baseline twice, one table of ratios each:
# on DF³'s backbone and token count (foresight, like for like) and as DINO-Foresight publishes it
# (foresight_published), with the cached variants of both (docs/benchmarks.md).
defaults:
  - paper

preset: published
targets_preset: published   # the targets (vs `foresight`) are the bench=paper ones, at the paper's scale
only: [df3_warp_xcorr, df3_streaming, foresight, foresight_cached, foresight_published, foresight_published_cached]
ratios_vs: [foresight, foresight_published]
methods:
  # as DINO-Foresight publishes it: DINOv2 ViT-B/14 + 4 registers at 448x896 in one window (32x64 patches + 5 prefix
  # tokens), features of blocks 3, 6, 9, 12; bench=paper's predictor and DPT head
  foresight_published:
    pipeline: foresight
    backbone:
      source: timm
      name: vit_base_patch14_reg4_dinov2
      checkpoint: null
      context_layer: 8          # not read by the baseline (it walks blocks 1..12 itself)
      model_kwargs: {img_size: [448, 896]}
    image_size: [448, 896]
    window: null                # the whole image, as DINO-Foresight runs it
  foresight_published_cached:
    pipeline: foresight_cached
    backbone: ${..foresight_published.backbone}
    image_size: ${..foresight_published.image_size}
    window: null
