"""data=video: seconds to frames (a non-integer ratio, a variable frame rate), the split by source, random access
against a sequential decode, each bad input, the index cache, and one stage-2 step through df3-train. The videos
are written here (64x64, a few seconds); each frame shows its own number as 16 black-or-white 8-px blocks."""

from __future__ import annotations

import json
import os
import warnings
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from torch.utils.data import DataLoader

from df3.cli.runner import train
from df3.config import CONF_DIR
from df3.data import video
from df3.data.datamodule import DF3DataModule, collate
from df3.data.errors import DatasetError
from df3.data.transforms import denormalize
from df3.data.video import (
    SPLIT_FILE,
    VideoClips,
    VideoReader,
    index_source,
    index_videos,
    loader_throughput,
    nearest_frames,
    split_sources,
)

SIZE = 64
STEP = 3 / 17
MEAN = STD = (0.5, 0.5, 0.5)


def frame_image(number: int, size: int = SIZE) -> np.ndarray:
    """RGB uint8 [size, size, 3]: bit b of ``number`` is block (b // 8, b % 8) of the top two rows of 8-px blocks."""
    image = np.zeros((size, size, 3), np.uint8)
    for b in range(16):
        r, c = divmod(b, 8)
        if (number >> b) & 1:
            image[r * 8 : (r + 1) * 8, c * 8 : (c + 1) * 8] = 255
    image[16:, :, 1] = (number * 37) % 256
    return image


def frame_number(image: np.ndarray) -> int:
    return sum(1 << b for b in range(16) if image[(b // 8) * 8 : (b // 8 + 1) * 8, (b % 8) * 8 : (b % 8 + 1) * 8].mean()
               > 128)


def write_video(path: Path, frames: int, fps: int = 30, pts_ms: list[int] | None = None, gop: int = 10,
                codec: str = "libx264", size: int = SIZE, faststart: bool = False, open_gop: bool = False) -> Path:
    """A video of ``frames`` numbered frames, a keyframe every ``gop`` and (H.264) two B-frames between references,
    so decode order differs from presentation order; ``open_gop``: B-frames before a keyframe refer across it;
    ``pts_ms``: each frame's timestamp in ms (a variable frame rate); ``faststart``: an mp4 with its index (moov)
    before the frames."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"movflags": "+faststart"} if faststart else {}) as out:
        stream = out.add_stream(codec, rate=fps)
        stream.width = stream.height = size
        stream.pix_fmt = "yuv420p"
        x264 = f"keyint={gop}:min-keyint={gop}:bframes=2:b-adapt=0:scenecut=0:open-gop={int(open_gop)}"
        stream.options = {"x264-params": x264} if codec == "libx264" else {"g": str(gop)}
        if pts_ms is not None:
            stream.codec_context.time_base = Fraction(1, 1000)
        for f in range(frames):
            frame = av.VideoFrame.from_ndarray(frame_image(f, size), format="rgb24")
            if pts_ms is not None:
                frame.pts, frame.time_base = pts_ms[f], Fraction(1, 1000)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def write_frames(folder: Path, frames: int, odd: int | None = None) -> Path:
    """A folder of numbered PNG frames; frame ``odd`` is written at another size."""
    folder.mkdir(parents=True)
    for f in range(frames):
        image = frame_image(f, SIZE if f != odd else SIZE + 16)
        cv2.imwrite(str(folder / f"{f:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return folder


def decode_all(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def numbers(frames: torch.Tensor) -> list[int]:
    """The frame numbers shown by a reader's normalised frames [T, 3, H, W]."""
    images = (denormalize(frames, MEAN, STD).clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()
    return [frame_number(im) for im in images]


def clips(sources, mode="forecasting", **kwargs) -> VideoClips:
    return VideoClips(sources, mode, image_size=(SIZE, SIZE), mean=MEAN, std=STD, augment=False, **kwargs)


def test_seconds_to_frames_at_a_non_integer_ratio(tmp_path):
    """30 fps and a 3/17 s step (5.29 frames): frame round((t0 + k step) fps), by timestamp, and the frames read."""
    path = write_video(tmp_path / "cam.mp4", 75)
    source = index_source(path, tmp_path, tmp_path / "index", 17.0)
    assert source.kind == "video" and len(source.times) == 75 and (source.height, source.width) == (SIZE, SIZE)
    np.testing.assert_allclose(source.times, np.arange(75) / 30, atol=1e-9)
    rng = np.random.default_rng(0)
    for t0 in rng.uniform(0, 1.2, 40):
        wanted = t0 + STEP * np.arange(5)
        if np.any(np.abs((wanted * 30) % 1 - 0.5) < 1e-6):
            continue  # a tie: nearest_frames takes the earlier frame
        assert nearest_frames(source.times, wanted).tolist() == np.round(wanted * 30).astype(int).tolist()
    # the training stride 2 of the protocol is 2/17 s: 3.53 frames at 30 fps
    ds = clips([source], train_strides=[2])
    torch.manual_seed(0)
    for _ in range(3):
        item = ds[0]
        ids = item["context_frame_ids"].tolist() + item["target_frame_ids"].tolist()
        times = torch.cat([item["context_times"], item["target_times"]]).numpy()
        assert np.abs(np.diff(times) - 2 / 17).max() <= 1 / 30 + 1e-9 and item["stride"] == 2  # each within 1/2 frame
        assert numbers(torch.cat([item["frames"], item["target_frames"]])) == ids
        assert item["city"] == "cam.mp4" and item["sequence"] == "000000" and not item["has_label"]
    # eval: the protocol in seconds, both horizons score the same frame (4 + 2 steps into the segment)
    short, mid = clips([source], "eval", horizon="short")[0], clips([source], "eval", horizon="mid")[0]
    a = round(6 * STEP * 30)
    assert short["annotated_frame_id"] == mid["annotated_frame_id"] == a == short["target_frame_ids"][-1]
    assert short["context_frame_ids"].tolist() == [round(k * STEP * 30) for k in (2, 3, 4, 5)]
    assert mid["target_frame_ids"].tolist() == [round(k * STEP * 30) for k in (4, 5, 6)]
    assert numbers(mid["frames"]) == [round(k * STEP * 30) for k in (0, 1, 2, 3)]


def test_a_clip_starts_on_a_frame_drawn_as_the_png_reader_draws_it():
    """A 30-frame snippet at 17 fps: the first context frame is uniform over the frames that leave room for the
    span (0 .. 29 - span, as CityscapesSequences draws it), each clip on the 17 fps grid."""
    source = video.VideoIndex(name="s.mp4", path=Path("s.mp4"), kind="video", times=np.arange(30) / 17,
                              height=SIZE, width=SIZE)
    ds = clips([source], train_strides=[4])
    rng = np.random.default_rng(0)
    firsts = []
    for _ in range(4000):
        context, targets, stride = ds.clip_times(0, rng)
        ids = nearest_frames(source.times, context + targets)
        np.testing.assert_allclose(source.times[ids], context + targets, atol=1e-9)  # every time is a frame's
        assert stride == 4 and np.diff(ids).tolist() == [4] * 4
        firsts.append(int(ids[0]))
    counts = np.bincount(firsts, minlength=30)
    assert counts[14:].sum() == 0 and counts[:14].min() > 0.8 * 4000 / 14  # starts 0..13 (span 16), end ones too


def test_variable_frame_rate(tmp_path):
    """Irregular timestamps: each wanted time takes the frame with the nearest timestamp, whatever the count."""
    rng = np.random.default_rng(1)
    pts_ms = np.cumsum(np.r_[0, rng.integers(12, 70, 59)]).tolist()
    for suffix in (".mkv", ".mp4"):
        path = write_video(tmp_path / f"vfr{suffix}", 60, pts_ms=pts_ms)
        source = index_source(path, tmp_path, tmp_path / "index", 17.0)
        np.testing.assert_allclose(source.times, np.array(pts_ms) / 1000, atol=1e-9)
        wanted = rng.uniform(0, pts_ms[-1] / 1000, 50)
        brute = np.abs(np.array(pts_ms)[None] / 1000 - wanted[:, None]).argmin(1)
        assert nearest_frames(source.times, wanted).tolist() == brute.tolist()
        item = clips([source], "eval", horizon="mid")[0]
        context = [k * STEP for k in range(4)]
        assert item["context_frame_ids"].tolist() == nearest_frames(source.times, context).tolist()
        assert numbers(item["frames"]) == item["context_frame_ids"].tolist()


def test_the_split_is_by_source_deterministic_and_written(tmp_path):
    names = [f"robot/run_{i:02d}.mp4" for i in range(60)]
    split = split_sources(names, 0.25)
    assert split == split_sources(list(reversed(names)), 0.25)  # order does not matter
    assert sorted(split["train"] + split["val"]) == sorted(names) and 5 <= len(split["val"]) <= 25
    assert set(split_sources(names, 0.5)["val"]) >= set(split["val"])  # a larger share only adds sources
    for pair in (["a.mp4", "b.mp4"], ["x.mp4", "y.mkv"]):  # two sources: one in each split
        assert all(len(v) == 1 for v in split_sources(pair, 0.2).values())
    assert split_sources(names, 0.0)["val"] == [] and split_sources(names, 1.0)["train"] == []
    for i in range(3):
        write_video(tmp_path / "videos" / f"cam{i}.mkv" if i else tmp_path / "videos" / "sub" / "cam0.mkv", 40)
    first = index_videos(tmp_path / "videos", val_fraction=0.5)
    record = json.loads((tmp_path / "videos" / ".df3_index" / SPLIT_FILE).read_text())
    assert record["train"] + record["val"] and sorted(record["train"] + record["val"]) == [
        "cam1.mkv", "cam2.mkv", "sub/cam0.mkv"]
    assert record == split_sources(record["train"] + record["val"], 0.5) | {
        "version": 1, "root": str(tmp_path / "videos"), "val_fraction": 0.5, "skipped": {}}
    again = index_videos(tmp_path / "videos", val_fraction=0.5)
    assert {k: [s.name for s in v] for k, v in first.splits.items()} == {k: [s.name for s in v]
                                                                        for k, v in again.splits.items()}


def test_random_access_equals_a_sequential_decode(tmp_path, monkeypatch):
    path = write_video(tmp_path / "long.mp4", 150, gop=12, open_gop=True)
    with av.open(str(path)) as c:  # B-frames: the packets' pts are out of order
        decode_order = [p.pts for p in c.demux(c.streams.video[0]) if p.pts is not None]
    assert decode_order != sorted(decode_order)
    sequential = decode_all(path)
    source = index_source(path, tmp_path, tmp_path / "index", 17.0)
    assert source.keyframes.sum() >= 10 and [frame_number(f) for f in sequential] == list(range(150))
    reader = VideoReader(source)
    rng = np.random.default_rng(2)
    for _ in range(8):
        start = int(rng.integers(0, 120))
        ids = sorted(rng.choice(np.arange(start, start + 30), 5, replace=False).tolist())
        got = reader.read(ids)
        assert all(np.array_equal(g, sequential[i]) for g, i in zip(got, ids))
    fresh = VideoReader(source)  # a clip near the end decodes from its keyframe, not from frame 0
    assert np.array_equal(fresh.read([147])[0], sequential[147]) and fresh.decoded <= 13
    reader.close(), fresh.close()
    monkeypatch.setattr(video, "MAX_OPEN", 1)  # one open file per process: opening one closes the other
    for ids in ([140, 141], [5], [100, 149]):
        assert all(np.array_equal(g, sequential[i]) for g, i in zip(reader.read(ids), ids))
        assert np.array_equal(fresh.read([ids[0]])[0], sequential[ids[0]])
        assert reader._container is None and fresh._container is not None
    folder = write_frames(tmp_path / "frames", 20)
    frames = VideoReader(index_source(folder, tmp_path, tmp_path / "index", 17.0))
    assert [frame_number(f) for f in frames.read([19, 3, 3])] == [19, 3, 3]


def test_bad_input_is_left_out_with_one_warning_or_refused_when_strict(tmp_path, monkeypatch):
    root = tmp_path / "videos"
    root.mkdir()
    write_video(root / "good.mp4", 60)
    write_video(root / "good.avi", 60, codec="mpeg4")
    write_frames(root / "good_frames", 25)
    (root / "unreadable.mp4").write_bytes(os.urandom(4000))
    whole = write_video(tmp_path / "whole.mkv", 90).read_bytes()
    (root / "truncated.mkv").write_bytes(whole[: len(whole) // 2])  # demuxes to half, the header says 3 s
    whole = write_video(tmp_path / "whole.mp4", 90).read_bytes()
    (root / "truncated.mp4").write_bytes(whole[: len(whole) // 2])  # the index (moov) at the end is gone
    whole = write_video(tmp_path / "faststart.mp4", 90, faststart=True).read_bytes()
    (root / "truncated_faststart.mp4").write_bytes(whole[: len(whole) // 2])  # 45 of the 90 frames its index lists
    write_video(root / "short.mp4", 15)  # 0.5 s: shorter than one clip
    write_frames(root / "mixed_frames", 25, odd=7)  # one frame of another size

    def datamodule(missing: str, **kwargs) -> DF3DataModule:
        dm = DF3DataModule(root, source="video", image_size=(SIZE, SIZE), batch_size=2, missing=missing,
                           val_fraction=0.0, val_sets=[], **kwargs)
        dm.setup("fit")
        return dm

    bad = ["unreadable.mp4", "truncated.mkv", "truncated.mp4", "truncated_faststart.mp4", "short.mp4", "mixed_frames"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dm = datamodule("skip")
    left_out = [w for w in caught if "left out" in str(w.message)]
    assert len(left_out) == 1 and all(name in str(left_out[0].message) for name in bad)
    assert sorted(dm.video_set.skipped) == sorted(bad)
    assert {dm.train_set[i]["city"] for i in range(len(dm.train_set))} == {"good.mp4", "good.avi", "good_frames"}
    why = dm.video_set.skipped
    assert "unreadable" in why["unreadable.mp4"] and "unreadable" in why["truncated.mp4"]
    assert "truncated" in why["truncated.mkv"] and "truncated" in why["truncated_faststart.mp4"]
    assert "shorter than one clip" in why["short.mp4"] and "another size" in why["mixed_frames"]
    assert "000007.png" in why["mixed_frames"]
    for name in bad:  # strict: refused at index time, naming the file
        with pytest.raises(DatasetError, match=name):
            datamodule("strict", videos=["good.mp4", name])
    assert len(datamodule("strict", videos=["good.mp4", "good.avi", "good_frames"]).train_set) == 3

    # the index is cached by size and mtime: nothing is probed again, until a file changes
    def no_probe(path):
        raise AssertionError(f"probed {path} again")

    monkeypatch.setattr(video, "_index_video", no_probe)
    assert len(datamodule("skip").train_set) == 3
    write_video(root / "good.mp4", 45)
    with pytest.raises(AssertionError, match="probed .*good.mp4 again"):
        datamodule("skip")


def test_one_stage2_step_through_df3_train(tmp_path):
    """df3-train data=video on a tiny random-init backbone: one step, validation's feature cosine at t+1 and t+3,
    with the feature cache (keys: source, sequence, frame); and the loader's frames/s."""
    root = tmp_path / "videos"
    root.mkdir()
    for i in range(3):
        write_video(root / f"cam{i}.mp4", 60)
    overrides = [
        "data=video", f"data.root={root}", "data.image_size=[64,64]", "data.batch_size=2", "data.num_workers=0",
        "data.augment=false", "data.val_fraction=0.4", "stage.feature_cache=true", "stage.segmenter_ckpt=null",
        "backbone=tiny", "backbone.checkpoint=null", "backbone.context_layer=2", "backbone.model_kwargs.patch_size=16",
        "backbone.model_kwargs.embed_dim=64", "backbone.model_kwargs.depth=3", "backbone.model_kwargs.num_heads=2",
        "trainer.max_steps=1", "trainer.log_every_n_steps=1", "trainer.enable_progress_bar=false",
        "callbacks.progress_bar=null", "logger=none", f"paths.output_dir={tmp_path / 'run'}",
    ]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    assert cfg.data.context_step_s == 3 / 17 and cfg.data.source == "video"
    summary = train(cfg)
    assert summary["global_step"] == 1
    rows = {(r["method"], r["horizon"]): r for r in summary["rows"]}
    assert set(rows) == {(m, h) for m in ("oracle", "copy_last", "df3") for h in ("short", "mid")}
    assert all(-1 <= rows[(m, h)]["feature_cos"] <= 1 for m in ("copy_last", "df3") for h in ("short", "mid"))
    cache = summary["module"].cache.store
    assert cache and all(k.split("/")[0].startswith("cam") and k.split("/")[1] == "000000" for k in cache)
    assert json.loads((root / ".df3_index" / SPLIT_FILE).read_text())["val"]

    dm = DF3DataModule(root, source="video", image_size=(SIZE, SIZE), batch_size=2, val_sets=[], val_fraction=0.0)
    dm.setup("fit")
    speed = loader_throughput(dm.train_dataloader(), batches=3, warmup=1)
    assert speed["frames"] == speed["clips"] * 5 and speed["clips"] >= 3 and speed["frames_per_s"] > 0
    # files this process has open are closed before a worker forks (an inherited decoder hangs the worker)
    worker = DataLoader(dm.train_set, batch_size=2, num_workers=1, timeout=60, collate_fn=collate)
    assert next(iter(worker))["frames"].shape == (2, 4, 3, SIZE, SIZE)
