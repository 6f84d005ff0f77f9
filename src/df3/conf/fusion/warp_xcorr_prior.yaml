# MACF with df3's constant-velocity flow prior (the embedded default's DF³, experiment=demo): the paper's MACF, whose
# flow also reads the cross-correlation's match offsets and starts at "keep moving as from T-1 to T". On the
# embedded default the paper's flow branch learns almost no motion; with the prior DF³ reaches warp_ego at t+1
# (docs/forecaster.md, *The flow branch*). fusion=warp_xcorr is the paper's.
defaults:
  - warp_xcorr
  - _self_

flow_from_xcorr: true
