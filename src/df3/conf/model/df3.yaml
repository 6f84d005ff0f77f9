# The DF³ forecaster. backbone, image_size (the window) and fusion (conf/fusion/) are passed at instantiate time.
_target_: df3.forecaster.DF3Forecaster
num_context: ${data.num_context}   # T context frames per forecast: the data group states it once
context_attention: joint    # joint: context attends across the T frames (the paper); frame: within each frame (cacheable);
                            # causal: frame j attends to frames <= j, as loss.supervise=all trains (train = eval)
query_init_std: 0.02        # truncated-normal std of the prediction queries
compile: false              # torch.compile the terminal-block passes: true, or torch.compile kwargs, e.g. {mode: max-autotune}
action: "off"               # df3 extension (docs/actions.md): where the ego's action per forecast step enters. off: observation only
                            # (the paper's model, exactly); queries: an action embedding added to the prediction queries; fusion:
                            # FiLM of the fusion's flow branch and gate; flow: an ego-flow field (per cell, times the action) added to the
                            # fusion's flow. Not off needs data.actions=true (the vehicle files)
action_scale: [2.0, 0.1]    # one unit of the action embedding's input: metres of displacement, radians of heading change per step
action_hidden_dim: 64       # width of the action embedding's hidden layer
rollout_warp: chain         # df3 extension: what rollout step k > 1 warps. chain: the step-(k-1) forecast (the paper's autoregression);
                            # anchor: the last observed frame, by the flows of steps 1..k composed (one resample, not k;
                            # a fusion without a warp branch rolls out as chain; docs/forecaster.md, *The rollout's warp*)
