# EoMT-style task queries on the frozen terminal blocks (df3.segmenter.EoMTSegmenter), values as in EoMT (Kerssies et
# al., CVPR 2025); backbone and image_size (the window) are passed at instantiate time, the 19 classes are the data's
# (df3.data.cityscapes.NUM_CLASSES). On a CPU use fewer, e.g. segmenter.num_queries=16 segmenter.loss.num_points=1024
_target_: df3.segmenter.EoMTSegmenter
num_queries: 100            # task queries Q
num_upscale_blocks: null    # null = max(1, log2(patch_size) - 2) 2x ScaleBlocks: masks at 1/4 for patch 16
masked_attn: true           # EoMT's masked attention with annealing (training only)
mask_annealing_start: null  # per terminal block, fraction of training where its mask probability starts to fall;
mask_annealing_end: null    #   null = EoMT's staggered schedule (training cut into n_terminal + 2 equal parts)
poly_power: 0.9             # (1 - t)^poly_power decay of the mask probability within a block's window
loss:
  _target_: df3.segmenter.MaskClassificationLoss
  num_points: 12544         # points sampled per mask for BCE / dice (Mask2Former, EoMT)
  oversample_ratio: 3.0
  importance_sample_ratio: 0.75
  class_weight: 2.0
  mask_weight: 5.0
  dice_weight: 5.0
  no_object_weight: 0.1
  ignore_index: 255
