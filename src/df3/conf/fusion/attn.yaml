# Ablation "Attn": the patch queries attend to all T*N context tokens through one added attention layer.
name: attn
num_heads: 4          # heads of the added attention layer (embed_dim must be divisible by it)
hidden_dim: null      # width of the prefix extrapolator's MLP; null = embed_dim // 2
shortcut: true        # false: no f_T shortcut, patch = q + residual as the paper writes it (Table II's second reading)
