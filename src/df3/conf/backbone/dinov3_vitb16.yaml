# The paper's backbone: DINOv3 ViT-B/16 (timm). Real weights: checkpoint=/path/to/dinov3_vitb16.pth
# (Meta's official .pth or a timm .safetensors), or pretrained=true where the hub is reachable.
_target_: df3.backbone.FrozenViT
source: timm
name: vit_base_patch16_dinov3
checkpoint: null
pretrained: false
context_layer: 8          # L1 = output of block 8 of 12; the last 4 blocks are the terminal blocks (L2)
model_kwargs: {}
