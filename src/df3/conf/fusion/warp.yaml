# Ablation "Warp": the flow branch alone, same gating as MACF.
name: warp
hidden_dim: null      # width of the fusion MLPs; null = embed_dim // 2
gate_init: 4.0        # sigmoid(4) = 0.98: the residual starts open (untrained = copy-last)
shortcut: true        # false: no f_T shortcut, patch = q + residual as the paper writes it (Table II's second reading)
