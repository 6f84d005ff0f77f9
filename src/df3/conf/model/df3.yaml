# The DF³ forecaster (df3.forecaster.DF3Forecaster); backbone, image_size (the window) and fusion (conf/fusion/)
# are passed at instantiate time.
_target_: df3.forecaster.DF3Forecaster
num_context: ${data.num_context}   # T context frames per forecast: the data group states it once
context_attention: joint    # joint: context attends across the T frames (the paper); frame: within each frame (cacheable);
                            # causal: frame j attends to frames <= j, as loss.supervise=all trains (train = eval)
query_init_std: 0.02        # truncated-normal std of the prediction queries
compile: false              # torch.compile the terminal-block passes: true, or torch.compile kwargs, e.g. {mode: max-autotune}
rollout_warp: chain         # df3 extension: what rollout step k > 1 warps. chain: the step-(k-1) forecast (the paper);
                            # anchor: the last observed frame, by the flows of steps 1..k composed (docs/forecaster.md)
pixel_flow: null            # df3 extension: dis = the optical flow of the last two frames' pixels as the warp branch's prior,
                            # dis_fine = the same at full resolution, slower (df3.fusion.pixel_flow; needs a warp branch);
                            # null = the paper
