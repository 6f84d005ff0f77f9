# DINOv2 ViT-B/14 with 4 registers (timm): absolute position embeddings instead of RoPE.
_target_: df3.backbone.FrozenViT
source: timm
name: vit_base_patch14_reg4_dinov2
checkpoint: null
pretrained: false
context_layer: 8
model_kwargs:
  dynamic_img_size: true
