"""The forecaster's own numbers in docs/forecaster.md: the ViT-B/16 parameter budget and GFLOPs of each pass
(meta device), the embedded default's forward latency on CPU, and the cross-correlation branch's peak heap.
``python -m df3.cli.forecaster_report`` prints them."""

from __future__ import annotations

import statistics
import time

import torch
from omegaconf import OmegaConf

from df3.backbone import FrozenViT, param_count
from df3.bench.measures import flops_of
from df3.config import CONF_DIR
from df3.forecaster import DF3Forecaster
from df3.fusion.xcorr import XcorrBranch
from df3.utils.heap import glibc_live_heap

TINY_IMAGE = (128, 128)  # the embedded default's frames (conf/data/synthetic.yaml): 16x16 cells of patch 8


def xcorr_peak_heap_mib(grid=(48, 48), dim=768, radii=(1, 2, 4, 8)) -> float | None:
    """Peak live CPU heap (glibc mallinfo2, sampled after every op) of the cross-correlation branch, forward +
    backward, B=1, over what was live before. None where glibc is not the allocator."""
    from torch.utils._python_dispatch import TorchDispatchMode

    live = glibc_live_heap()
    if live is None:
        return None

    class Peak(TorchDispatchMode):
        peak = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            self.peak = max(self.peak, live())
            return out

    branch = XcorrBranch(dim, grid, dim // 2, radii, tau=0.1)
    last, prev = torch.randn(1, grid[0] * grid[1], dim), torch.randn(1, grid[0] * grid[1], dim)
    before = live()
    with Peak() as probe:
        branch(last, prev)[0].square().mean().backward()  # [0]: M_xcorr
    return (probe.peak - before) / 2**20


def _tiny(node: dict) -> FrozenViT:
    return FrozenViT(node["source"], node["name"], context_layer=node["context_layer"],
                     model_kwargs=node["model_kwargs"])


def forecaster_report(repeats: int = 20, threads: int | None = None, heap: bool = True) -> dict:
    """ViT-B/16 DINOv3 (context_layer 8, 768x768, T=4, warp_xcorr) counted on the meta device; the embedded
    default's architecture (conf/backbone/tiny.yaml, random init) timed on CPU at its 128x128 frames."""
    fusion = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "fusion" / "warp_xcorr.yaml"))
    model = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "model" / "df3.yaml"))
    model.pop("_target_")
    model["num_context"] = 4  # T = 4 as in the paper (the yaml reads it from the data group, absent here)
    out = {}
    with torch.device("meta"):
        bb = FrozenViT("timm", "vit_base_patch16_dinov3", context_layer=8)
        fc = DF3Forecaster(bb, (768, 768), fusion=fusion, **model)
        ctx = torch.empty(1, fc.num_context, fc.num_tokens, bb.embed_dim)
        out["vitb_trainable"] = fc.num_trainable_parameters()
        out["vitb_backbone"] = param_count(bb)
        out["vitb_queries"] = fc.prediction_queries.numel()
        out["vitb_fusion"] = param_count(fc.fusion, trainable_only=True)
        out["vitb_gflops_forward"] = flops_of(fc, ctx) / 1e9
        out["vitb_gflops_forward_all"] = flops_of(fc.forward_all,
                                                  torch.empty(1, fc.num_context + 1, *ctx.shape[2:])) / 1e9
        out["vitb_gflops_encode"] = flops_of(bb.encode, torch.empty(1, 3, 768, 768)) / 1e9
        fc_frame = DF3Forecaster(bb, (768, 768), fusion=fusion, **{**model, "context_attention": "frame"})
        out["vitb_gflops_forward_frame"] = flops_of(fc_frame, ctx) / 1e9
        state = fc_frame.init_stream()
        for t in range(fc_frame.num_context - 1):
            fc_frame.stream_push(state, ctx[:, t])
        out["vitb_gflops_stream_step_frame"] = flops_of(
            lambda: fc_frame.forecast_stream(fc_frame.stream_push(state, ctx[:, -1]))) / 1e9
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    tiny = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "backbone" / "tiny.yaml"))
    bb = _tiny(tiny)  # random init: latency and FLOPs do not depend on the weights
    fc = DF3Forecaster(bb, TINY_IMAGE, fusion=fusion, **model).eval()
    ctx = bb.encode_context(torch.randn(1, fc.num_context, 3, *TINY_IMAGE))
    times = []
    with torch.no_grad():
        for i in range(repeats + 3):
            t0 = time.perf_counter()
            fc(ctx)
            if i >= 3:
                times.append(time.perf_counter() - t0)
    out["tiny_forward_ms_median"] = 1e3 * statistics.median(times)
    with torch.device("meta"):  # the same architecture, counted where FlopCounterMode sees the attention
        meta_fc = DF3Forecaster(_tiny(tiny), TINY_IMAGE, fusion=fusion, **model)
        out["tiny_gflops_forward"] = flops_of(meta_fc, torch.empty(ctx.shape)) / 1e9
    out["tiny_image"] = list(TINY_IMAGE)
    out["xcorr_peak_mib"] = xcorr_peak_heap_mib() if heap else None  # heap=False: skip the 48x48 x 768 branch
    out["xcorr_peak_why_none"] = "not glibc" if heap else "not measured (heap=False)"
    out["xcorr_unfold_mib"] = sum((2 * r + 1) ** 2 for r in (1, 2, 4, 8)) * 48 * 48 * 768 * 4 / 2**20
    out["tiny_trainable"] = fc.num_trainable_parameters()
    out["torch_threads"] = torch.get_num_threads()
    return out


def format_report(r: dict, repeats: int) -> str:
    peak = f"n/a ({r['xcorr_peak_why_none']})" if r["xcorr_peak_mib"] is None else f"{r['xcorr_peak_mib']:.0f} MiB"
    h, w = r["tiny_image"]
    return "\n".join([
        "ViT-B/16 DINOv3, context_layer=8, 768x768 window, T=4, warp_xcorr (meta device):",
        f"  trainable parameters {r['vitb_trainable'] / 1e6:.2f} M (queries {r['vitb_queries'] / 1e6:.2f} M, "
        f"fusion {r['vitb_fusion'] / 1e6:.2f} M) = {100 * r['vitb_trainable'] / r['vitb_backbone']:.1f}% of the "
        f"backbone's {r['vitb_backbone'] / 1e6:.2f} M",
        f"  GFLOPs (FlopCounterMode, 2 per multiply-add): forward {r['vitb_gflops_forward']:.1f} (joint), "
        f"{r['vitb_gflops_forward_frame']:.1f} (frame); forward_all (supervise=all, joint) "
        f"{r['vitb_gflops_forward_all']:.1f}; streaming step in frame mode (push one frame + forecast) "
        f"{r['vitb_gflops_stream_step_frame']:.1f}; encode one frame to L1 {r['vitb_gflops_encode']:.1f}",
        f"embedded default's architecture (conf/backbone/tiny.yaml, random init), {h}x{w}, T=4, B=1, CPU, "
        f"{r['torch_threads']} threads:",
        f"  forward median of {repeats} after warm-up: {r['tiny_forward_ms_median']:.1f} ms "
        f"({r['tiny_gflops_forward']:.2f} GFLOPs on the meta device, {r['tiny_trainable'] / 1e6:.2f} M trainable)",
        f"cross-correlation branch, 48x48 patches, C=768, radii 1,2,4,8, B=1, forward + backward, CPU: peak "
        f"heap {peak} (an unfold of every window would hold {r['xcorr_unfold_mib']:.0f} MiB by itself)",
    ])  # fmt: skip
