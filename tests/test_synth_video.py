"""df3-synth format=video: the world seen at another frame rate moves the same way, the videos hold the PNG tree's
frames (up to the codec), a long video's scenes keep every clip inside one snippet, and bad scene files are named."""

from __future__ import annotations

import json

import av
import numpy as np
import pytest

from df3.cli.synth import main as synth_main
from df3.data.errors import DatasetError
from df3.data.synthetic import SyntheticCityConfig, plan_of, render_snippet
from df3.data.synthetic.plan import SNIPPET_LENGTH, frame_times, resample
from df3.data.synthetic.video import VIDEO_MARKER, snippet_frames, write_videos
from df3.data.video import VideoClips, index_videos, read_scenes

CFG = SyntheticCityConfig.from_dict({"image_size": [64, 64], "num_sequences": {"train": 3, "val": 0}})


def decode(path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255**2 / max(mse, 1e-12)))


def test_a_frame_rate_samples_the_same_motion():
    assert np.array_equal(frame_times(17, 17), np.arange(SNIPPET_LENGTH))
    t34 = frame_times(34, 17)
    assert len(t34) == 2 * SNIPPET_LENGTH - 1 and t34[-1] == SNIPPET_LENGTH - 1 and t34[1] == 0.5
    plan = plan_of(CFG, "train", 0)
    same, fine = resample(plan, frame_times(17, 17)), resample(plan, t34)
    assert np.array_equal(same.camera_z, plan.camera_z)
    for a, b in zip(plan.objects, fine.objects):
        assert np.allclose(b.x[::2], a.x) and np.allclose(b.z[::2], a.z)  # every other frame: the world's frames
        assert np.allclose(b.z[1::2], (a.z[:-1] + a.z[1:]) / 2)  # between them: halfway
    assert np.allclose(fine.ego_speed[::2], plan.ego_speed / 2)  # metres per frame at twice the rate


def test_at_17_fps_a_video_snippet_holds_the_png_frames():
    rendered = [rgb for rgb, _ in render_snippet(CFG, "train", 0)]
    assert all(np.array_equal(a, b) for a, b in zip(snippet_frames(CFG, "train", 0, 17), rendered))


def test_videos_are_written_once_with_their_scenes_and_read_as_clips(tmp_path):
    root = write_videos(CFG, tmp_path / "v17", fps=17)
    marker = json.loads((root / VIDEO_MARKER).read_text())
    assert marker["fps"] == 17 and marker["world"] == CFG.to_dict()
    # snippet cities: one video per snippet; the continuous city (simburg): one long video and its scenes
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*.mp4")) == [
        "train/simburg.mp4", "train/synthtown/synthtown_000000.mp4", "train/synthtown/synthtown_000001.mp4"]
    frames = decode(root / "train/synthtown/synthtown_000000.mp4")
    rendered = [rgb for rgb, _ in render_snippet(CFG, "train", 0)]
    assert len(frames) == SNIPPET_LENGTH and min(psnr(a, b) for a, b in zip(frames, rendered)) > 27  # yuv420p, crf 17
    scenes = read_scenes(root / "train/simburg.mp4")
    assert scenes == ((0.0, 29 / 17),)  # one simburg snippet in a 3-snippet world
    assert write_videos(CFG, root, fps=17) == root  # the same videos: nothing written
    with pytest.raises(DatasetError, match="another world or frame rate"):
        write_videos(CFG, root, fps=34)


def test_no_clip_spans_a_scene_cut(tmp_path):
    synth_main([f"root={tmp_path / 'v34'}", "format=video", "fps=34", "image_size=[64,64]",
                "num_sequences.train=4", "num_sequences.val=0", "cities.train=[simburg]", "cities.val=[]"])
    source = index_videos(tmp_path / "v34", val_fraction=0).splits["train"][0]
    assert len(source.times) == 4 * 59 and len(source.scenes) == 4
    clips = VideoClips([source], "forecasting", image_size=(64, 64), augment=False)
    assert len(clips) == 4  # one item per snippet, as in the PNG tree
    rng = np.random.default_rng(0)
    for index in range(len(clips)):
        for _ in range(20):
            context, targets, _ = clips.clip_times(index, rng)
            inside = [a - 1e-9 <= context[0] and targets[-1] <= b + 1e-9 for a, b in source.scenes]
            assert sum(inside) == 1


@pytest.mark.parametrize("text, match", [("[1, 2]", "expected"), ('{"scenes": [[2, 1]]}', "start_s < end_s"),
                                         ('{"scenes": []}', "one or more")])
def test_a_bad_scenes_file_is_named(tmp_path, text, match):
    (tmp_path / "a.mp4").write_bytes(b"")
    (tmp_path / "a.scenes.json").write_text(text)
    with pytest.raises(DatasetError, match=match) as err:
        read_scenes(tmp_path / "a.mp4")
    assert "a.scenes.json" in str(err.value)


def test_png_format_refuses_another_frame_rate():
    with pytest.raises(SystemExit, match="needs format=video"):
        synth_main(["fps=34", "stats_only=true"])


def test_the_video_loader_is_timed_against_the_step_it_feeds(tmp_path, capsys):
    from df3.bench.timing import video_throughput

    root = write_videos(CFG, tmp_path / "v17", fps=17)
    result = video_throughput(root / "train", batches=2, batch_size=2, step_batches=1,
                              overrides=["data.image_size=[64,64]"])
    assert result["loader"]["frames"] == 5 * result["loader"]["clips"]  # T = 4 context frames + 1 target per clip
    assert result["step"]["frames_per_step"] in (5, 10)  # one batch of 1 or 2 clips (3 snippets, batch 2)
    assert result["loader_over_step"] == pytest.approx(result["loader"]["frames_per_s"]
                                                       / result["step"]["frames_per_s"])
    assert "the loader yields" in capsys.readouterr().out


def test_lossless_videos_hold_the_rendered_frames_bit_for_bit(tmp_path):
    root = write_videos(CFG, tmp_path / "lossless", fps=17, lossless=True)
    frames = decode(root / "train/synthtown/synthtown_000000.mp4")
    rendered = [rgb for rgb, _ in render_snippet(CFG, "train", 0)]
    assert len(frames) == SNIPPET_LENGTH and all(np.array_equal(a, b) for a, b in zip(frames, rendered))
