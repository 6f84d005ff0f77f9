# DINO-Foresight-style baseline (df3.baselines.foresight) at the paper's size: features of 4 layers
# (default: blocks 3, 6, 9, 12 of a 12-block ViT), PCA to 1152, a 12-layer masked feature transformer
# (hidden 1152, 8 heads, MLP ratio 4). backbone and image_size are passed by the code that builds it.
# Its read-out, df3.baselines.dpt.DPTHead, defaults to the paper's: features 256, out_channels 128/256/512/512.
_target_: df3.baselines.foresight.ForesightForecaster
num_context: ${data.num_context}   # T: the data group states it once
layers: null
pca_dim: 1152
depth: 12
hidden_dim: 1152
num_heads: 8
mlp_ratio: 4.0
dropout: 0.1
loss_beta: 0.1
