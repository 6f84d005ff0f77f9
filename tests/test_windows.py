"""The one sliding window: split/stitch round trip, edge alignment and overlap averaging."""

import pytest
import torch

from df3.data.windows import split_windows, stitch_windows, window_starts


def test_two_to_one_input_is_two_square_windows_and_round_trips():
    x = torch.randn(2, 3, 48, 96)  # 768x1536 in miniature
    windows, layout = split_windows(x, window=48, stride=48)
    assert windows.shape == (4, 3, 48, 48)
    assert layout.origins == ((0, 0), (0, 48))
    assert torch.equal(windows[1], x[0, :, :, 48:])  # batch-major: image 0's windows first
    assert torch.equal(stitch_windows(windows, layout), x)


def test_overlapping_windows_are_averaged():
    x = torch.zeros(1, 1, 4, 10)
    windows, layout = split_windows(x, window=(4, 6), stride=(4, 4))
    assert layout.origins == ((0, 0), (0, 4))
    windows = torch.stack([torch.full((1, 4, 6), 1.0), torch.full((1, 4, 6), 3.0)])
    out = stitch_windows(windows, layout)
    assert torch.equal(out[0, 0, 0], torch.tensor([1, 1, 1, 1, 2, 2, 3, 3, 3, 3], dtype=torch.float32))
    x = torch.randn(2, 5, 20, 50)
    assert torch.allclose(stitch_windows(*split_windows(x, (12, 16), (5, 9))), x)


def test_last_window_is_flush_with_the_edge():
    assert window_starts(100, 48, 48) == [0, 48, 52]
    assert window_starts(96, 48, 32) == [0, 32, 48]
    with pytest.raises(ValueError, match="larger than the input side"):
        window_starts(40, 48, 48)
    with pytest.raises(ValueError, match="stride"):
        window_starts(100, 48, 64)


def test_stitch_at_patch_resolution():
    x = torch.randn(1, 3, 32, 64)
    windows, layout = split_windows(x, 32, 16)
    logits = torch.nn.functional.avg_pool2d(windows, 16)  # one logit per 16x16 patch
    out = stitch_windows(logits, layout)
    assert out.shape == (1, 3, 2, 4)
    assert torch.allclose(out, torch.nn.functional.avg_pool2d(x, 16), atol=1e-6)
    with pytest.raises(ValueError, match="whole output pixel"):
        stitch_windows(torch.nn.functional.avg_pool2d(windows, 32), layout)
