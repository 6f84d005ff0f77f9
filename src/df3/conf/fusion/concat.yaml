# Ablation "Concat": queries + every context frame's patch feature at the same cell through one MLP; no motion model.
name: concat
hidden_dim: null      # width of the fusion MLP; null = embed_dim // 2
shortcut: true        # false: no f_T shortcut, patch = q + residual as the paper writes it (Table II's second reading)
