# The feature loss: (1 - cos) + lambda_huber * Huber on patch and prefix tokens, + lambda_nce * patch InfoNCE.
# num_prefix_tokens is passed at instantiate time.
_target_: df3.losses.FeatureLoss
lambda_huber: 0.5
lambda_nce: 0.5
nce_temperature: 0.1
huber_delta: 1.0
lambda_task: 0.0      # df3 extension: + KL of the frozen segmenter's read-out, forecast vs true target (label-free); 0 = paper
supervise: last       # last: forecaster(context) vs frame T+1; all: forecaster.forward_all(frames), every step;
                      # rollout (df3): K = data.num_targets autoregressive steps, as the mid-term protocol
