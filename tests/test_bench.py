"""df3-bench: FLOPs that match the formulas, stages that add up, streaming cheaper than a full forecast, the
backbone counted once, and the real entry point writing the report on a tiny small-preset run."""

import json
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torch.utils.flop_counter import FlopCounterMode

from conftest import TINY, tiny_backbone
from df3.attention import block_forward
from df3.backbone import FrozenViT
from df3.bench import StageMeter, build, count_flops, count_params, markdown, measure_latency, run_bench
from df3.bench.measures import bench_dtype
from df3.config import conf_dir
from df3.data.cityscapes import NUM_CLASSES

TINY_OVERRIDES = [
    "bench.backbone.model_kwargs={embed_dim:48,depth:4,num_heads:2}", "bench.backbone.context_layer=2",
    "bench.image_size=[64,128]", "bench.window=[64,64]", "bench.segmenter.num_queries=10",
    "bench.foresight={pca_dim:48,depth:2,hidden_dim:48,num_heads:4}",
    "bench.dpt={features:16,out_channels:[8,16,32,32]}",
    "bench.fusions.xcorr.radii=[1,2]", "bench.fusions.warp_xcorr.radii=[1,2]",
]


def tiny_cfg(*overrides) -> dict:
    with initialize_config_dir(conf_dir(), version_base="1.3"):
        cfg = compose("bench", overrides=["bench=small", *TINY_OVERRIDES, *overrides])
    return OmegaConf.to_container(cfg.bench, resolve=True)


def block_flops(n: int, C: int) -> int:
    """One pre-norm ViT block on n tokens: qkv, attention (QK^T and AV), proj, 4x MLP; 2 FLOPs per MAC."""
    return 2 * n * C * 3 * C + 4 * n * n * C + 2 * n * C * C + 2 * n * C * 4 * C * 2


def test_vit_block_flops_match_the_formula_on_meta():
    source, name, kwargs = TINY["dinov3"]
    with torch.device("meta"):
        bb = FrozenViT(source, name, context_layer=2, model_kwargs=kwargs)
    grid = (4, 6)
    n, C = bb.num_tokens(grid), bb.embed_dim
    blk = bb.blocks[0]
    assert type(blk).__name__ == "EvaBlock"
    x = torch.empty(1, n, C, device="meta")
    with FlopCounterMode(display=False) as counter:
        block_forward(blk, x, bb.rope(bb.positions(grid, device="meta"), grid))
    assert counter.get_total_flops() == block_flops(n, C)


def test_stages_add_up_and_follow_what_each_method_encodes():
    cfg = tiny_cfg()
    names = ["df3_warp_xcorr", "df3_streaming", "copy_last", "foresight", "foresight_cached"]
    pipes = build(cfg, names, "meta")
    flops = {n: count_flops(p, batch=1) for n, p in pipes.items()}
    for n, f in flops.items():
        assert f["gflops"] == pytest.approx(sum(f["flops_breakdown"].values())), n
        assert all(v >= 0 for v in f["flops_breakdown"].values()), n
    T, nw = cfg["num_context"], 2
    bb = pipes["df3_warp_xcorr"].backbone
    N = bb.num_tokens(bb.grid_size(cfg["window"]))
    df3, stream, copy = (flops[n]["flops_breakdown"] for n in ("df3_warp_xcorr", "df3_streaming", "copy_last"))
    # every context frame of every window through the context blocks
    assert df3["context_blocks"] == pytest.approx(T * nw * bb.context_layer * block_flops(N, bb.embed_dim) / 1e9)
    assert copy["context_blocks"] == pytest.approx(df3["context_blocks"] / T)  # copy-last encodes the last frame
    assert stream["context_blocks"] == pytest.approx(df3["context_blocks"] / T)  # streaming: one new frame
    assert stream["context_pass"] > 0 and df3["fusion"] > 0 and stream["fusion"] == pytest.approx(df3["fusion"])
    assert flops["df3_streaming"]["gflops"] < flops["df3_warp_xcorr"]["gflops"]
    fs, fc = flops["foresight"]["flops_breakdown"], flops["foresight_cached"]["flops_breakdown"]
    assert fc["backbone_blocks"] == pytest.approx(fs["backbone_blocks"] / T)
    assert fc["predictor"] == pytest.approx(fs["predictor"])  # its predictor still sees all T+1 frames


def test_each_read_out_of_depth_and_normals_is_counted_as_its_own_stage():
    """``dense: [depth, normals]``: DF³'s read-out is one more terminal-block pass and a linear layer per task, the
    baseline's a DPT head per task; what they add is exactly their stages, so a table can state each one's cost."""
    cfg = tiny_cfg()
    names = ["df3_warp_xcorr", "df3_dense", "foresight", "foresight_dense"]
    pipes = build(cfg, names, "meta")
    flops = {n: count_flops(p, batch=1) for n, p in pipes.items()}
    bb, nw = pipes["df3_dense"].backbone, 2
    h, w = bb.grid_size(cfg["window"])
    for dense, base, parts in (("df3_dense", "df3_warp_xcorr", ("dense_readout", "depth_head", "normals_head")),
                               ("foresight_dense", "foresight", ("dense_readout", "depth_head", "normals_head"))):
        d = flops[dense]["flops_breakdown"]
        assert flops[dense]["gflops"] - flops[base]["gflops"] == pytest.approx(sum(d[p] for p in parts)), dense
        assert all(d[p] > 0 for p in parts), dense
    d = flops["df3_dense"]["flops_breakdown"]
    assert d["depth_head"] == pytest.approx(nw * 2 * h * w * bb.embed_dim * 256 / 1e9)  # one linear layer per patch
    assert d["normals_head"] == pytest.approx(nw * 2 * h * w * bb.embed_dim * 3 / 1e9)
    f = flops["foresight_dense"]["flops_breakdown"]
    assert f["depth_head"] > f["normals_head"] > 100 * d["normals_head"]  # a DPT head per task
    assert count_params(pipes["df3_dense"])["params_trainable"] > count_params(pipes["df3_warp_xcorr"])[
        "params_trainable"]


def test_parameters_count_the_shared_backbone_once():
    cfg = tiny_cfg()
    pipes = build(cfg, ["df3_warp_xcorr", "foresight"], "meta")
    df3, fs = pipes["df3_warp_xcorr"], pipes["foresight"]
    backbone = sum(p.numel() for p in df3.backbone.parameters())
    own = sum(p.numel() for m in (df3.forecaster, df3.segmenter) for n, p in m.named_parameters()
              if not n.startswith("backbone."))
    counted = count_params(df3)
    assert counted["params_total"] == backbone + own
    assert counted["params_trainable"] == own  # the frozen backbone is not trainable
    f = count_params(fs)
    assert f["params_trainable"] == f["params_total"] - backbone > 0


def test_latency_runs_the_streaming_paths_on_real_tensors():
    cfg = tiny_cfg()
    pipes = build(cfg, ["df3_streaming", "foresight_cached"], "cpu")
    lat = measure_latency(pipes, batch=1, device=torch.device("cpu"), repeats=1, warmup=0)
    assert all(r["latency_ms"] > 0 and r["latency_repeats"] == 1 for r in lat.values())
    assert [len(s.frames) for s in pipes["df3_streaming"].streams] == [cfg["num_context"]]  # the ring stays at T
    out = pipes["df3_streaming"].run(pipes["df3_streaming"].inputs(1, "cpu"), StageMeter())
    assert out.shape == (1, NUM_CLASSES, *cfg["image_size"])


def test_bench_dtype_runs_the_timed_forwards_under_autocast(tmp_path):
    """bench.dtype=bfloat16: the latency forwards (and the state the streaming inputs fill) run under autocast, the
    weights stay float32; the report records the dtype; another value names the key."""
    seen = []
    for dtype in ("float32", "bfloat16"):
        cfg = tiny_cfg(f"bench.dtype={dtype}")
        pipes = build(cfg, ["df3_streaming"], "cpu")
        block = pipes["df3_streaming"].backbone.blocks[0].mlp  # blocks are walked part by part (df3.attention)
        hook = block.register_forward_hook(lambda m, args, out, dtype=dtype: seen.append((dtype, out.dtype)))
        measure_latency(pipes, batch=1, device=torch.device("cpu"), repeats=1, warmup=0, dtype=bench_dtype(cfg))
        hook.remove()
        assert {p.dtype for p in pipes["df3_streaming"].backbone.parameters()} == {torch.float32}
        kv = pipes["df3_streaming"].streams[0].kv[-1][0].k  # the cached keys the inputs filled
        assert kv.dtype == (torch.bfloat16 if dtype == "bfloat16" else torch.float32)
    assert {d for _, d in seen} == {torch.float32, torch.bfloat16}
    assert all((d == torch.bfloat16) == (name == "bfloat16") for name, d in seen)
    report = run_bench({**tiny_cfg("bench.dtype=bfloat16"), "only": ["copy_last"], "measure": ["latency"],
                        "repeats": 1, "warmup": 0}, tmp_path / "bench.json", echo=False)
    assert report["dtype"] == "bfloat16" and report["methods"]["copy_last"]["latency_ms"] > 0
    assert "bfloat16 autocast" in (tmp_path / "bench.md").read_text()
    with pytest.raises(ValueError, match="bench.dtype='fp8'"):
        bench_dtype({"dtype": "fp8"})


def test_one_window_at_a_time_gives_the_batched_forecast():
    """bench.window_batch=1 runs each window through encode, forecast and read-out alone (one window's working
    memory, docs/benchmarks.md): the logits and the FLOPs are the batched run's, for every pipeline."""
    names = ["df3_warp_xcorr", "df3_streaming", "copy_last", "foresight", "foresight_cached"]
    out, flops = {}, {}
    for wb in (None, 1):
        pipes = build(tiny_cfg(f"bench.window_batch={'null' if wb is None else wb}"), names, "cpu")
        for n, pipe in pipes.items():
            assert pipe.window_batch == wb
            torch.manual_seed(1)
            inputs = pipe.inputs(2, "cpu")  # 2 images x 2 windows: chunks of one window cross the image boundary
            with torch.no_grad():
                out[n, wb] = pipe.run(inputs, StageMeter())
        if wb == 1:
            assert len(pipes["df3_streaming"].streams) == 4  # one stream per window
        flops[wb] = {n: count_flops(p, batch=1)["gflops"] for n, p in build(tiny_cfg(
            f"bench.window_batch={'null' if wb is None else wb}"), names, "meta").items()}
    for n in names:
        assert out[n, None].shape == (2, NUM_CLASSES, 64, 128), n
        torch.testing.assert_close(out[n, 1], out[n, None], atol=1e-4, rtol=1e-4, msg=n)
        assert flops[1][n] == pytest.approx(flops[None][n], rel=1e-6), n
    with pytest.raises(ValueError, match="bench.window_batch=0"):
        build(tiny_cfg("bench.window_batch=0"), ["copy_last"], "meta")


def test_small_preset_entry_point_writes_the_report(tmp_path, monkeypatch):
    from df3.cli.bench import main

    out = tmp_path / "bench.json"
    argv = ["df3-bench", "bench=small", *TINY_OVERRIDES, "bench.only=[df3_warp_xcorr,foresight]", "bench.repeats=2",
            "bench.warmup=0", "bench.memory_jobs=2", "bench.window_batch=1", f"bench.output={out}",
            f"hydra.run.dir={tmp_path / 'run'}"]
    monkeypatch.setattr(sys, "argv", argv)
    main()
    report = json.loads(out.read_text())
    md = (tmp_path / "bench.md").read_text()
    assert md.startswith("# df3-bench") and "(1 at a time, bench.window_batch)" in md and report["window_batch"] == 1
    for key in ("device", "preset", "methods", "ratios_vs", "ratios", "targets", "memory_measure"):
        assert report[key], key
    assert report["preset"] == "small" and report["ratios_vs"] == "foresight"
    for name, r in report["methods"].items():
        for key in ("gflops", "params_total", "params_trainable", "latency_ms", "latency_spread_ms", "peak_mem_mb"):
            assert isinstance(r[key], (int, float)) and r[key] > 0, (name, key)
        assert r["flops_breakdown"] and all(v >= 0 for v in r["flops_breakdown"].values())
        assert set(report["ratios"][name]) == {"gflops", "params", "latency", "peak_mem"}
    assert report["ratios"]["foresight"]["gflops"] == 1.0
    assert report["targets"]["gflops"]["met"] in (True, False)
    assert report["targets"]["streaming_gflops"]["met"] is None  # df3_streaming was not run


def test_bench_module_imports_torch_only_and_refuses_unknown_methods():
    code = ("import sys, df3.bench; heavy = [m for m in ('timm', 'transformers', 'hydra', 'lightning', 'omegaconf') "
            "if m in sys.modules]; print(heavy)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "[]"
    with pytest.raises(ValueError, match="unknown methods"):
        run_bench({**tiny_cfg(), "only": ["df3_nope"]}, echo=False)


def test_a_method_in_its_own_setting_and_one_table_per_baseline():
    """A baseline on its own backbone and input (as bench=published runs DINO-Foresight's published setting):
    methods on the same backbone share it, each method's setting is recorded, one ratio table per baseline."""
    other = {"pipeline": "foresight", "image_size": [56, 112], "window": None,
             "backbone": {"source": "timm", "name": "vit_small_patch14_reg4_dinov2", "checkpoint": None,
                          "context_layer": 2, "model_kwargs": {"embed_dim": 48, "depth": 4, "num_heads": 2,
                                                               "img_size": [56, 112]}}}
    cfg = tiny_cfg()
    cfg["methods"]["foresight_v2"] = other
    cfg.update(only=["df3_warp_xcorr", "foresight", "foresight_v2"], ratios_vs=["foresight", "foresight_v2"],
               measure=["flops", "params"])
    pipes = build(cfg, cfg["only"], "meta")
    assert pipes["df3_warp_xcorr"].backbone is pipes["foresight"].backbone is not pipes["foresight_v2"].backbone
    assert pipes["foresight_v2"].grid == (4, 8) and pipes["foresight_v2"].window == (56, 112)
    report = run_bench(cfg, echo=False)
    assert set(report["comparisons"]) == {"foresight", "foresight_v2"} and report["ratios_vs"] == "foresight"
    assert report["comparisons"]["foresight_v2"]["foresight_v2"]["gflops"] == 1.0
    assert report["ratios"] == report["comparisons"]["foresight"]
    setting = report["methods"]["foresight_v2"]["setting"]
    assert setting["backbone"] == "vit_small_patch14_reg4_dinov2" and setting["num_windows"] == 1
    assert setting["tokens_per_window"] == 5 + 32 and report["methods"]["foresight"]["setting"]["num_windows"] == 2
    md = markdown(report)
    assert md.count("Ratios (×) are to") == 2 and "Settings:" in md and "as one window" in md


def test_published_preset_composes():
    with initialize_config_dir(conf_dir(), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("bench", overrides=["bench=published"]).bench, resolve=True)
    assert cfg["ratios_vs"] == ["foresight", "foresight_published"] and cfg["preset"] == "published"
    assert cfg["image_size"] == [768, 1536] and cfg["backbone"]["name"] == "vit_base_patch16_dinov3"  # DF³: paper
    for name in ("foresight_published", "foresight_published_cached"):
        spec = cfg["methods"][name]
        assert spec["backbone"]["name"] == "vit_base_patch14_reg4_dinov2", name
        assert spec["image_size"] == [448, 896] and spec["window"] is None, name
        assert name in cfg["only"]


def test_training_flops_count_the_frozen_passes_once():
    from df3.bench import count_train_flops

    cfg = tiny_cfg()
    pipes = build(cfg, ["df3_warp_xcorr", "foresight"], "meta")
    train = count_train_flops(pipes["df3_warp_xcorr"], batch=1)
    stages = count_flops(pipes["df3_warp_xcorr"], batch=1)["flops_breakdown"]
    encode = (stages["embed"] + stages["context_blocks"]) / cfg["num_context"]  # one frame, both windows
    forecast = stages["forecast_terminal"] + stages["fusion"]
    # T+1 frozen encodes, the forecast pass once, its query rows and fusion twice more (backward)
    assert ((cfg["num_context"] + 1) * encode + forecast < train["forecasting"]
            < (cfg["num_context"] + 1) * encode + 3 * forecast)
    assert train["segmentation"] > encode + 3 * stages["task"] * 0.9
    assert count_train_flops(pipes["foresight"], batch=1) is None


def test_peak_heap_by_stage_names_the_stages_of_a_forecast():
    report = run_bench({**tiny_cfg(), "only": ["df3_warp_xcorr"], "measure": ["memory_stages"]}, echo=False)
    heap = report["methods"]["df3_warp_xcorr"]["peak_heap_by_stage"]
    if heap is None:
        pytest.skip("glibc's mallinfo2 is not available")
    assert {"resident", "embed", "context_blocks", "forecast_terminal", "task"} <= set(heap)
    assert all(v >= heap["resident"] > 0 for k, v in heap.items() if k != "resident")
    assert "Peak live CPU heap by stage" in markdown(report)


def test_candidate_actions_share_one_context_and_cost_less_than_k_forecasts(tmp_path):
    """bench.action=flow: the DF³ methods become action-conditioned, and the report (printed and bench.json)
    holds the GFLOPs of one full forecast of a new frame and of K candidate actions from one shared context; with
    action off it holds nothing of the kind."""
    cfg = tiny_cfg("bench.action=flow", "bench.only=[df3_warp_xcorr,df3_streaming,copy_last]",
                   "bench.measure=[flops,params]")
    report = run_bench(cfg, tmp_path / "bench.json", echo=False)
    written = json.loads((tmp_path / "bench.json").read_text())["methods"]
    for name in ("df3_warp_xcorr", "df3_streaming"):
        c = written[name]["candidate_actions"]
        assert c["action"] == "flow"
        for h in ("t+1", "t+3"):
            v = c[h]
            full, cands = v["full_forecast"], {int(k): g for k, g in v["candidates"].items()}
            assert sorted(cands) == [1, 2, 4], (name, h)
            assert cands[1] == pytest.approx(full), (name, h)  # one candidate is one forecast
            for k in (2, 4):
                assert full < cands[k] < k * full, (name, h, k)  # K candidates cost less than K forecasts
            assert 0 < v["extra_candidate"] < full, (name, h)
        assert c["t+3"]["full_forecast"] > c["t+1"]["full_forecast"]
    # the same passes the pipelines run: a streamed frame is df3_streaming's forecast, all T frames df3's
    methods = report["methods"]
    assert methods["df3_streaming"]["candidate_actions"]["t+1"]["full_forecast"] == pytest.approx(
        methods["df3_streaming"]["gflops"])
    assert methods["df3_warp_xcorr"]["candidate_actions"]["t+1"]["full_forecast_from_scratch"] == pytest.approx(
        methods["df3_warp_xcorr"]["gflops"])
    assert "candidate_actions" not in methods["copy_last"]
    assert "Candidate actions (model=df3_actions" in markdown(report)
    off = run_bench({**tiny_cfg(), "only": ["df3_streaming"], "measure": ["flops"]}, echo=False)
    assert "candidate_actions" not in off["methods"]["df3_streaming"] and "Candidate actions" not in markdown(off)
    with pytest.raises(ValueError, match="bench.methods.df3_concat: .*fusion=concat has none"):
        build(tiny_cfg("bench.action=flow"), ["df3_concat"], "meta")
    with pytest.raises(ValueError, match="bench.action='queries'; expected one of"):
        build(tiny_cfg("bench.action=queries"), ["df3_warp_xcorr"], "meta")


def test_forecaster_report_counts_attention_on_the_meta_device():
    """python -m df3.cli.forecaster_report's numbers exist; its FLOPs are counted on the meta device, where
    FlopCounterMode sees scaled_dot_product_attention (on CPU tensors it does not: the fused kernel is missed)."""
    from df3.backbone import FrozenViT
    from df3.bench.forecaster import forecaster_report, format_report
    from df3.bench.measures import flops_of
    from df3.forecaster import DF3Forecaster

    r = forecaster_report(repeats=1, threads=1, heap=False)  # the heap probe is a full ViT-B-width branch
    assert r["vitb_gflops_forward_frame"] < r["vitb_gflops_forward"] < r["vitb_gflops_forward_all"]
    assert r["tiny_forward_ms_median"] > 0 and r["tiny_gflops_forward"] > 0
    assert "GFLOPs on the meta device" in format_report(r, 1) and "n/a (not measured" in format_report(r, 1)
    fc = DF3Forecaster(tiny_backbone(), (32, 32)).eval()
    ctx = torch.randn(1, fc.num_context, fc.num_tokens, fc.backbone.embed_dim)
    cpu = flops_of(fc, ctx)  # grad mode on: FlopCounterMode's module hooks need it (see count_flops)
    source, name, kwargs = TINY["dinov3"]
    with torch.device("meta"):  # the same architecture on the meta device, as the report and df3-bench count
        bb = FrozenViT(source, name, context_layer=2, model_kwargs=kwargs)
        meta = flops_of(DF3Forecaster(bb, (32, 32)), torch.empty(ctx.shape))
    assert meta > cpu > 0
