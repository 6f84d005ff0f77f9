"""The streaming step's speed in three runtimes, side by side on one machine: torch eager, ``torch.compile`` and
onnxruntime (``python -m df3.cli.timing runtimes``).

Every runtime runs the same function, ``df3.deploy.export.StreamStep`` (what one ``StreamingForecaster.push``
computes: normalise, windows, encode, context state, forecasts at every horizon, read-out of the frame and of each
forecast), on the same frames, at the same thread count. Beside it, each runtime runs the *floor*, ``FloorStep``:
one encode plus one read-out of the same frame, the least a perception loop does per frame without forecasting.
A forecaster with ``model.pixel_flow`` gets a zero prior in the step: its optical flow (OpenCV's DIS, outside the
graph, the same NumPy code whatever the runtime: ``df3.utils.motion``) is timed on its own, frame by frame on the
same frames, and a ready frame costs the step plus the prior.

The step costs more FLOPs than the floor (a forecast pass per horizon step, and one read-out per forecast), so
latency is judged against FLOPs: ``overhead = step latency / (floor latency x step FLOPs / floor FLOPs)``, 1.0
when the step runs as efficiently per FLOP as the floor. FLOPs are ``torch.utils.flop_counter`` counts of the eager
graph (2 per multiply-add; attention through SDPA's math path, which the counter sees), the same graph every
runtime runs.

Timing: after warm-up (which holds ``torch.compile``'s compilation), the runtimes take turns frame by frame, step
then floor, so that drift on a shared machine hits them alike; a runtime's step is counted on ready frames only
(its state holds T frames).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from df3.deploy.export import OPSET, StreamStep, _onnx_export, check_exportable, eager_passes, export_step
from df3.deploy.stream import StreamingForecaster, nearest_rank
from df3.utils.motion import gray_windows, motion_cells

RUNTIMES = ("eager", "compile", "onnx")
OVERHEAD_GOAL = 1.2  # issue 30: the fastest runtime's step within 1.2x the floor's latency per FLOP


class FloorStep(nn.Module):
    """One encode plus one read-out of the same frame, as the step does them (``StreamStep.encode_frame``,
    ``StreamStep.read_out``): frame uint8 [H, W, 3] -> (labels [1, H, W] uint8, logits [1, K, H, W])."""

    def __init__(self, step: StreamStep):
        super().__init__()
        self.step = step

    def forward(self, frame: torch.Tensor):
        # frame: [H, W, 3] uint8 -> labels [1, H, W], logits [1, K, H, W]
        return self.step.read_out([self.step.encode_frame(frame)])


def count_flops(module: nn.Module, args: tuple) -> int:
    """FLOPs of one call (``FlopCounterMode``; SDPA through its math path so that attention is counted)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        module(*args)
    return int(counter.get_total_flops())


class Runtime:
    """One runtime's step and floor: ``step(frame, state) -> (outputs, new state)``, ``floor(frame) -> outputs``,
    numpy in and out (the onnxruntime runner's interface), the torch runtimes converting at the edges."""

    def __init__(self, name: str, step: Callable, floor: Callable, state_names: Sequence[str], setup_s: float = 0.0):
        self.name, self._step, self._floor, self.state_names, self.setup_s = name, step, floor, state_names, setup_s

    def step(self, frame: np.ndarray, state: dict[str, np.ndarray], extra: Sequence[np.ndarray] = ()):
        # extra: the step's inputs after the state (model.pixel_flow's prior, an action), StreamStep's order
        out = self._step(frame, *state.values(), *extra)
        n = len(out) - len(self.state_names)
        return out[:n], dict(zip(self.state_names, out[n:]))

    def floor(self, frame: np.ndarray):
        return self._floor(frame)


def _torch_call(fn: Callable) -> Callable:
    def call(*arrays):
        with torch.inference_mode():
            out = fn(*(torch.as_tensor(a) for a in arrays))
        return [o.numpy() for o in out]

    return call


def build_runtimes(stream: StreamingForecaster, names: Sequence[str] = RUNTIMES, threads: int = 1,
                   workdir: str | Path | None = None, compile_options: dict | None = None) -> dict[str, Runtime]:
    """Each named runtime's step and floor for ``stream``'s modules (the ONNX files written under ``workdir``)."""
    unknown = [n for n in names if n not in RUNTIMES]
    if unknown:
        raise ValueError(f"runtimes={list(names)}: unknown {unknown}; expected some of {list(RUNTIMES)}")
    check_exportable(stream)
    step = StreamStep(stream).eval()
    floor = FloorStep(step).eval()
    state_names = list(step.state_shapes())
    out: dict[str, Runtime] = {}
    with eager_passes(stream.forecaster):  # the step's own functions, uncompiled: one graph for every runtime
        for name in names:
            t0 = time.perf_counter()
            if name == "eager":
                out[name] = Runtime(name, _torch_call(step), _torch_call(floor), state_names)
            elif name == "compile":
                opts = compile_options or {}
                out[name] = Runtime(name, _torch_call(torch.compile(step, **opts)),
                                    _torch_call(torch.compile(floor, **opts)), state_names)
            else:
                import onnx
                import onnxruntime as ort

                workdir = Path(workdir or tempfile.mkdtemp(prefix="df3_runtimes_"))
                step_path, floor_path = workdir / "step.onnx", workdir / "floor.onnx"
                export_step(stream, step_path)
                frame = step.example_inputs()[0]
                onnx.save(_onnx_export(floor, (frame,), ["frame"], ["labels", "logits"]), str(floor_path))
                options = ort.SessionOptions()
                options.intra_op_num_threads, options.inter_op_num_threads = int(threads), 1
                sessions = [ort.InferenceSession(str(p), options, providers=["CPUExecutionProvider"])
                            for p in (step_path, floor_path)]
                inputs = [[i.name for i in s.get_inputs()] for s in sessions]

                def run(session, names):
                    return lambda *arrays: session.run(None, dict(zip(names, arrays)))

                out[name] = Runtime(name, run(sessions[0], inputs[0]), run(sessions[1], inputs[1]), state_names)
            out[name].setup_s = time.perf_counter() - t0
    return out


def measure_runtimes(stream: StreamingForecaster, frames: int = 40, warmup: int | None = None,
                     names: Sequence[str] = RUNTIMES, threads: int = 1, seed: int = 0,
                     workdir: str | Path | None = None) -> dict:
    """Latency of the step per ready frame and of the floor in each runtime, their FLOPs and the overhead ratio.

    ``warmup`` frames (default: T, the frames before the first ready one, at least 3) are run and not timed; the
    first call of ``torch.compile`` compiles, and its time is in the result's ``setup_s`` and ``first_call_s``.
    """
    torch.set_num_threads(threads)
    step = StreamStep(stream).eval()
    with eager_passes(stream.forecaster):  # before any inference-mode call
        flops_step = count_flops(step, step.example_inputs())
        flops_floor = count_flops(FloorStep(step).eval(), step.example_inputs()[:1])
    runtimes = build_runtimes(stream, names, threads, workdir)
    T = stream.num_context
    warmup = max(T, 3) if warmup is None else warmup
    rng = np.random.default_rng(seed)
    shape = (*stream.image_size, 3)
    frame_list = [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(warmup + frames)]
    empty = {k: v.numpy() for k, v in step.empty_state().items()}
    extra = [t.numpy() for t in step.example_inputs()[1 + len(empty):]]  # a zero prior / action: the same work
    states = {n: dict(empty) for n in runtimes}
    step_ms = {n: [] for n in runtimes}
    floor_ms = {n: [] for n in runtimes}
    first_call = {}
    last = {}
    meta = step.metadata()
    prior_ms, previous = [], None  # model.pixel_flow: the prior of this frame's windows and the last frame's
    for i, frame in enumerate(frame_list):
        if step.pixel_flow:
            t0 = time.perf_counter()
            current = gray_windows(frame, meta["window"], meta["window_origins"])
            if previous is not None:
                motion_cells(previous, current, meta["patch_size"], step.pixel_flow)
            previous = current
            if i >= warmup:
                prior_ms.append(1e3 * (time.perf_counter() - t0))
        for name, rt in runtimes.items():
            ready = int(states[name]["count"]) + 1 >= T  # after this push the state holds T frames
            t0 = time.perf_counter()
            outputs, states[name] = rt.step(frame, states[name], extra)
            t1 = time.perf_counter()
            floor_out = rt.floor(frame)
            t2 = time.perf_counter()
            if i == 0:
                first_call[name] = t2 - t0
            if i >= warmup and ready:
                step_ms[name].append(1e3 * (t1 - t0))
                floor_ms[name].append(1e3 * (t2 - t1))
            last[name] = (outputs, floor_out)
    ratio = flops_step / flops_floor
    ref_logits = last[next(iter(runtimes))][0][1]
    rows = {}
    for name in runtimes:
        s, f = step_ms[name], floor_ms[name]
        med_s, med_f = statistics.median(s), statistics.median(f)
        logits = last[name][0][1]
        rows[name] = {
            "step_ms_median": round(med_s, 3), "step_ms_p90": round(nearest_rank(s, 0.9), 3),
            "floor_ms_median": round(med_f, 3), "floor_ms_p90": round(nearest_rank(f, 0.9), 3),
            "step_gflops": flops_step / 1e9, "floor_gflops": flops_floor / 1e9,
            "latency_ratio": med_s / med_f, "overhead": med_s / (med_f * ratio),
            "setup_s": round(runtimes[name].setup_s, 2), "first_call_s": round(first_call[name], 2),
            "logits_rel_to_first": float(np.linalg.norm(logits - ref_logits) / max(np.linalg.norm(ref_logits),
                                                                                   1e-12)),
        }  # fmt: skip
    fastest = min(rows, key=lambda n: rows[n]["step_ms_median"])
    prior = None if not prior_ms else {"estimator": step.pixel_flow, "ms_median": round(statistics.median(prior_ms), 3),
                                       "ms_p90": round(nearest_rank(prior_ms, 0.9), 3)}
    return {
        "stream": stream.describe(), "threads": threads, "torch": torch.__version__, "opset": OPSET,
        "frames_timed": len(step_ms[fastest]), "warmup_frames": warmup, "flops_ratio": ratio, "runtimes": rows,
        "fastest": fastest, "overhead_goal": OVERHEAD_GOAL,
        "goal_met": rows[fastest]["overhead"] <= OVERHEAD_GOAL, "pixel_prior": prior,
    }


def markdown(result: dict) -> str:
    """The table docs/deployment.md shows."""
    lines = ["| runtime | step per ready frame, median (p90) | floor: encode + read-out, median (p90) | "
             "step / floor latency | overhead (latency / floor x FLOPs ratio) | first call |",
             "|---|---|---|---|---|---|"]
    for name, r in result["runtimes"].items():
        lines.append(f"| {name} | {r['step_ms_median']:.1f} ({r['step_ms_p90']:.1f}) ms | {r['floor_ms_median']:.1f} "
                     f"({r['floor_ms_p90']:.1f}) ms | {r['latency_ratio']:.2f} | {r['overhead']:.2f} | "
                     f"{r['first_call_s'] + r['setup_s']:.1f} s |")
    one, best = next(iter(result["runtimes"].values())), result["runtimes"][result["fastest"]]
    verdict = "met" if result["goal_met"] else "not met"
    lines += ["", f"FLOPs per ready frame: step {one['step_gflops']:.3f} GFLOPs, floor {one['floor_gflops']:.3f} "
                  f"GFLOPs (ratio {result['flops_ratio']:.2f}); {result['frames_timed']} ready frames timed per "
                  f"runtime, {result['threads']} thread(s). Fastest: {result['fastest']}, overhead "
                  f"{best['overhead']:.2f} (goal <= {result['overhead_goal']}: {verdict})."]
    prior = result.get("pixel_prior")
    if prior:
        lines += ["", f"The pixel-flow prior (model.pixel_flow={prior['estimator']}: OpenCV's DIS on the windows of "
                      f"the last two frames, outside the graph, the same in every runtime): {prior['ms_median']:.1f} "
                      f"({prior['ms_p90']:.1f}) ms per frame, on top of the step."]
    return "\n".join(lines)
