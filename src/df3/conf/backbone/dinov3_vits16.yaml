# DINOv3 ViT-S/16 (timm).
_target_: df3.backbone.FrozenViT
source: timm
name: vit_small_patch16_dinov3
checkpoint: null
pretrained: false
context_layer: 8
model_kwargs: {}
