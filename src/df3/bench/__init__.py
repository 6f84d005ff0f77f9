"""df3-bench: what one forecast costs. GFLOPs, parameters, latency and peak memory of DF³ and its baselines.

Every method is a *pipeline* from context frames to per-pixel class logits of the next frame at the preset's full
image size (windows cut and stitched as in evaluation), the frozen backbone's work and the segmentation read-out
included: EoMT task queries for DF³ and copy-last, the DPT head for the DINO-Foresight-style baseline.

* FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` (2 FLOPs per multiply-add) per named stage, on the meta device,
  so a paper-scale count is instant; on CPU tensors the counter misses the fused SDPA kernel, on meta it is counted.
* Parameters: every parameter the method needs to forecast and read out, the shared frozen backbone included once
  (what the paper's "forecast parameters" column suggests), and the trainable part separately.
* Latency: median and spread over repeats after warm-up, all methods interleaved round-robin in one process so that
  drift hits them alike; real tensors on the run device.
* Peak memory: on a GPU ``torch.cuda.max_memory_allocated`` during the forward minus what was allocated before it,
  plus the method's resident weights, inputs and state; on a CPU a fresh ``python -m df3.bench --peak-rss METHOD``
  process per method (see ``MEMORY_MEASURE``).
* Candidate actions (``bench.action=flow``, docs/actions.md): the DF³ methods become action-conditioned
  (df3.actions.forecaster, ``model=df3_actions``) and each gets the GFLOPs of one full forecast of a new frame and of
  K candidate actions imagined from its one shared context (``candidate_flops``, the one place this is counted).

Importing this module imports torch only; df3's models are imported when a pipeline is built.
"""

from df3.bench.measures import (
    candidate_flops,
    count_candidate_flops,
    count_flops,
    count_params,
    count_train_flops,
    measure_cuda_memory,
    measure_latency,
)
from df3.bench.memory import MEMORY_MEASURE, measure_cpu_memory, peak_heap_child, peak_rss_child
from df3.bench.pipelines import PIPELINES, STAGES, Pipeline, StageMeter, build, selected_methods
from df3.bench.report import MEASURES, candidate_table, markdown, run_bench

__all__ = ["MEASURES", "MEMORY_MEASURE", "PIPELINES", "STAGES", "StageMeter", "Pipeline", "build", "candidate_flops",
           "candidate_table", "count_candidate_flops", "count_flops", "count_params", "count_train_flops", "markdown",
           "measure_cpu_memory", "measure_cuda_memory", "measure_latency", "peak_heap_child", "peak_rss_child",
           "run_bench", "selected_methods"]
