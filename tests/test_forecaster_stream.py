"""The streaming path: a ring buffer of L1 tokens (and, in frame mode, cached per-frame keys/values)."""

import pytest
import torch

from test_forecaster import context_of, forecaster


@pytest.mark.parametrize("context_attention", ["joint", "frame", "causal"])
def test_streaming_equals_forward_on_the_same_window(context_attention):
    fc = forecaster(context_attention)  # random fusion weights: the queries shape the forecast
    T = fc.num_context
    frames = context_of(fc, frames=T + 3)
    state = fc.init_stream()
    with torch.no_grad():
        for t in range(frames.shape[1]):
            fc.stream_push(state, frames[:, t])
            if t + 1 < T:
                assert not state.ready
                continue
            assert state.ready and len(state.frames) == T
            window = frames[:, t + 1 - T: t + 1]
            assert torch.allclose(fc.forecast_stream(state), fc(window), atol=1e-5), t


def test_frame_mode_computes_each_frame_once():
    """A push adds one frame's keys/values and keeps the others; forecasting runs no context pass at all."""
    fc = forecaster("frame")
    frames = context_of(fc, frames=5)
    state = fc.init_stream()
    calls = []
    context_pass = fc.context_pass
    fc.context_pass = lambda tokens, num_frames, *a, **k: calls.append(num_frames) or context_pass(tokens, num_frames,
                                                                                                       *a, **k)
    with torch.no_grad():
        for t in range(4):
            fc.stream_push(state, frames[:, t])
        kept = state.kv[1:]
        fc.stream_push(state, frames[:, 4])
        assert all(a is b for a, b in zip(state.kv[:3], kept)) and len(state.kv) == 4
        assert calls == [1] * 5
        fc.forecast_stream(state)
        assert calls == [1] * 5
        fc.rollout(frames[:, :4], 3)  # 4 context frames + 2 pushed forecasts, one frame each
        assert calls == [1] * 11


def test_stream_errors():
    fc = forecaster("frame")
    state = fc.init_stream()
    with pytest.raises(ValueError, match="holds 0 frame"):
        fc.forecast_stream(state)
    fc.stream_push(state, context_of(fc, frames=1)[:, 0])
    with pytest.raises(ValueError, match="batch 1, but the stream holds batch 2"):
        fc.stream_push(state, context_of(fc, batch=1, frames=1)[:, 0])
    with pytest.raises(ValueError, match="context_attention='frame'"):
        forecaster("joint").stream_push(state, context_of(fc, frames=1)[:, 0])


def test_precomputed_context_kv_equals_the_context_pass():
    """forward / rollout / forward_all given each frame's keys/values (the training loop's stage.context_cache)
    forecast what the context pass gives; only a frame-mode forecaster takes them."""
    fc = forecaster("frame")
    T = fc.num_context
    frames = context_of(fc, frames=T + 1)
    context = frames[:, :T]
    with torch.no_grad():
        kv = [fc.context_pass(context[:, t], 1, "frame")[0] for t in range(T)]  # per frame, per block
        assert torch.allclose(fc(context, context_kv=kv), fc(context), atol=1e-6)
        assert torch.allclose(fc.rollout(context, 2, context_kv=kv), fc.rollout(context, 2), atol=1e-6)
        for a, b in zip(fc.forward_all(frames, context_kv=kv), fc.forward_all(frames)):
            assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="expected 4 frames x 2 terminal blocks"):
        fc(context, context_kv=kv[:3])
    with pytest.raises(ValueError, match="only for model.context_attention=frame, this forecaster has 'joint'"):
        forecaster("joint")(context, context_kv=kv)
