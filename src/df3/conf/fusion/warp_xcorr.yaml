# MACF, the paper's fusion (DF³): flow warp branch + multi-radius latent cross-correlation, sigmoid-gated residual.
name: warp_xcorr
radii: [1, 2, 4, 8]   # cross-correlation search radii in patches; Table III varies them: [1] .. [1, 2, 4, 8, 16]
tau: 0.1              # initial softmax temperature of every radius (learned per radius, log-parametrised)
hidden_dim: null      # width of the fusion MLPs; null = embed_dim // 2
gate_init: 4.0        # gate bias at init: sigmoid(4) = 0.98, the residual starts open (untrained = copy-last)
flow_from_xcorr: false # df3 extension: the flow also reads the xcorr match offsets (constant-velocity prior); false = the paper
shortcut: true        # false: no f_T shortcut, patch = q + residual as the paper writes it (Table II's second reading)
