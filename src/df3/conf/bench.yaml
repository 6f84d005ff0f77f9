# df3-bench: what one forecast costs (GFLOPs, parameters, latency, peak memory) for DF³ and its baselines.
#   df3-bench bench=paper bench.measure=[flops,params]    # paper scale, counted on the meta device: instant
#   df3-bench bench=small                                 # everything, on this machine
#   df3-bench bench=paper bench.repeats=2 bench.warmup=1 bench.only=[df3_warp_xcorr,df3_streaming,foresight]
#   df3-bench bench=published bench.measure=[flops,params]   # also the baseline as DINO-Foresight publishes it
#   df3-bench bench=small bench.action=flow bench.measure=[flops,params]   # + GFLOPs of each extra candidate action
# Writes bench.json + bench.md to the Hydra run dir, or bench.output=PATH/bench.json.
defaults:
  - _self_
  - bench: small          # a preset (conf/bench/): its schema (df3.utils.schemas.BenchSchema), common.yaml, then its own keys
  # the fusion variants with their training defaults (conf/fusion/), e.g. bench.fusions.xcorr.radii=[1,2]
  - fusion@bench.fusions.concat: concat
  - fusion@bench.fusions.attn: attn
  - fusion@bench.fusions.warp: warp
  - fusion@bench.fusions.xcorr: xcorr
  - fusion@bench.fusions.warp_xcorr: warp_xcorr

hydra:
  run:
    dir: outputs/bench/${bench.preset}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
