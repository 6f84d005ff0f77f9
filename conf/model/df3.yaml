# The DF³ forecaster. backbone, image_size (the window) and fusion (conf/fusion/) are passed at instantiate time.
_target_: df3.forecaster.DF3Forecaster
num_context: 4              # T context frames per forecast
context_attention: joint    # joint: context attends across the T frames (the paper); frame: within each frame (cacheable);
                            # causal: frame j attends to frames <= j, as loss.supervise=all trains (train = eval)
query_init_std: 0.02        # truncated-normal std of the prediction queries
compile: false              # torch.compile the terminal-block passes: true, or torch.compile kwargs, e.g. {mode: max-autotune}
