# Ablation "Xcorr": the cross-correlation branch alone, same gating as MACF (its fuse shortcut is f_T - q).
name: xcorr
radii: [1, 2, 4, 8]   # cross-correlation search radii in patches
tau: 0.1              # initial softmax temperature of every radius (learned per radius, log-parametrised)
hidden_dim: null      # width of the fusion MLPs; null = embed_dim // 2
gate_init: 4.0        # sigmoid(4) = 0.98: the residual starts open (untrained = copy-last)
shortcut: true        # false: no f_T shortcut, patch = q + residual as the paper writes it (Table II's second reading)
