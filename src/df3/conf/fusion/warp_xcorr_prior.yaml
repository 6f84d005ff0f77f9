# MACF with df3's constant-velocity flow prior (experiment=demo's fusion; docs/forecaster.md): the flow also reads
# the cross-correlation's match offsets and starts at "keep moving as from T-1 to T". fusion=warp_xcorr is the paper's.
defaults:
  - warp_xcorr
  - _self_

flow_from_xcorr: true
