# The feature loss (df3.losses.FeatureLoss): (1 - cos) + lambda_huber * Huber on patch and prefix tokens (the paper's
# Eq. 8), + lambda_nce * patch InfoNCE. num_prefix_tokens is passed at instantiate time.
defaults:
  - feature_schema   # the keys and types this group may hold (df3.utils.schemas): a misspelt key fails at composition
  - _self_

_target_: df3.losses.FeatureLoss
lambda_huber: 0.5
lambda_nce: 0.5       # the paper's weight; the term is df3's reading (each forecast patch token's positive is the same
                      # cell of the true target, that frame's other cells its negatives); 0 drops it (a row of Table II)
nce_temperature: 0.1  # InfoNCE logits: cosine / nce_temperature
huber_delta: 1.0
lambda_task: 0.0      # df3 extension: + KL of the frozen segmenter's read-out, forecast vs true target (label-free); 0 = paper
supervise: last       # last: forecaster(context) vs frame T+1 only; all (the paper's Eq. 8, experiment=paper_table1):
                      # forecaster.forward_all(frames), every context step t -> t+1; rollout (df3): K = data.num_targets
                      # autoregressive steps, as the mid-term protocol
