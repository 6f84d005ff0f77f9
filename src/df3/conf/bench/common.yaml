# The keys every bench preset shares (not a preset itself: small.yaml and paper.yaml start from it, after the
# schema df3.utils.schemas.BenchSchema, which types them).
# name -> pipeline (df3.bench.PIPELINES) and its options; `fusion` names an entry of bench.fusions
methods:
  df3_concat: {pipeline: df3, fusion: concat}
  df3_attn: {pipeline: df3, fusion: attn}
  df3_warp: {pipeline: df3, fusion: warp}
  df3_xcorr: {pipeline: df3, fusion: xcorr}
  df3_warp_xcorr: {pipeline: df3, fusion: warp_xcorr}
  df3_streaming: {pipeline: df3_streaming, fusion: warp_xcorr}   # per new frame, context_attention=frame
  copy_last: {pipeline: copy_last}                               # encodes only the last frame
  foresight: {pipeline: foresight}                               # DINO-Foresight-style, all T frames
  df3_dense: {pipeline: df3, fusion: warp_xcorr, dense: [depth, normals]}   # + depth and normals (df3's read-out)
  foresight_dense: {pipeline: foresight, dense: [depth, normals]}          # + a DPT head per task (DINO-Foresight's)
  foresight_cached: {pipeline: foresight_cached}                 # the same with earlier frames' features cached
only: null                 # a list of method names to run a subset
action: "off"              # the DF³ methods' forecaster (a method may set its own; docs/actions.md): off (the paper's
                           # forecaster) or flow (the action-conditioned one, df3.actions.forecaster; fusions with a
                           # warp branch): adds the GFLOPs of one full forecast and of K candidate actions
candidates: {ks: [1, 2, 4], steps: [1, 3]}   # that table's candidate counts K and forecast steps (t+1, t+3)
measure: [flops, params, latency, memory]
batch_size: 1
window_batch: null         # windows per pass through a whole method (encode, forecast, read-out), then stitched:
                           # null = all of an image's windows batched; 1 = one window's working memory at a time
repeats: 10                # timed rounds (round-robin over methods) after `warmup` untimed ones
warmup: 2
device: auto               # auto = cuda if available, else cpu
tf32: false                # on a GPU: float32 matmuls on TF32 tensor cores (torch.set_float32_matmul_precision high)
dtype: float32             # float32 | bfloat16: latency and memory measured under torch.autocast at that dtype (CUDA,
                           # or CPU), weights kept float32; FLOPs and parameters do not depend on it
compile: false             # torch.compile DF³'s terminal-block passes: true or torch.compile kwargs (warm-up absorbs compiling)
memory_jobs: 1             # CPU peak-RSS processes run at a time (RSS is per process; timing is not affected)
memory_warmup: 1           # forwards before the measured one in each peak-memory process
output: null               # PATH (a .json file or a directory); null = the Hydra run directory
seed: 0
ratios_vs: foresight       # a method, or a list of them: one table of ratios each (bench=published)
targets_preset: paper      # the preset the targets are set for
targets:                   # ratio method / vs (default: the first of ratios_vs) must be <= max
  gflops: {method: df3_warp_xcorr, metric: gflops, max: 0.5, paper: 0.64}
  streaming_gflops: {method: df3_streaming, metric: gflops, max: 0.25}
  params: {method: df3_warp_xcorr, metric: params, max: 0.5, paper: 0.59}
  latency: {method: df3_warp_xcorr, metric: latency, max: 0.4, paper: 0.30}
  peak_mem: {method: df3_warp_xcorr, metric: peak_mem, max: 0.4, paper: 0.33}
