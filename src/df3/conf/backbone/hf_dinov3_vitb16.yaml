# DINOv3 ViT-B/16 through transformers (DINOv3ViTModel). checkpoint=<save_pretrained dir>, or name=<repo id>
# with pretrained=true where the hub is reachable. Random init uses model_kwargs as the config.
_target_: df3.backbone.FrozenViT
source: hf
name: facebook/dinov3-vitb16-pretrain-lvd1689m
checkpoint: null
pretrained: false
context_layer: 8
model_kwargs:
  hidden_size: 768
  intermediate_size: 3072
  num_hidden_layers: 12
  num_attention_heads: 12
  num_register_tokens: 4
  patch_size: 16
