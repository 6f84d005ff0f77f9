"""The synthetic moving-city world: deterministic bytes, motion that matters, safe writes."""

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from df3.cli import synth as synth_cli
from df3.data import synthetic as S
from df3.data.cityscapes import (
    CLASS_NAMES,
    LABEL_ID_TO_TRAIN_ID,
    LABEL_IDS,
    MOVING_CLASS_IDS,
    TRAIN_ID_TO_LABEL_ID,
    CityscapesSequences,
)
from df3.data.errors import DatasetError

TINY = {"num_sequences": {"train": 4, "val": 2}, "image_size": [64, 64]}


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def test_same_config_gives_identical_bytes_and_layout(tmp_path):
    a, b = S.generate(TINY, tmp_path / "a"), S.generate(TINY, tmp_path / "b")
    hashes = tree_hashes(a)
    assert hashes == tree_hashes(b)
    assert len([k for k in hashes if k.endswith("_leftImg8bit.png")]) == 6 * 30
    labels = sorted(k for k in hashes if k.endswith("_gtFine_labelIds.png"))
    # synthtown: one sequence number per snippet; simburg: one long run whose frame numbers keep counting
    assert labels[:4] == ["gtFine/train/simburg/simburg_000000_000026_gtFine_labelIds.png",
                          "gtFine/train/simburg/simburg_000000_000067_gtFine_labelIds.png",
                          "gtFine/train/synthtown/synthtown_000000_000019_gtFine_labelIds.png",
                          "gtFine/train/synthtown/synthtown_000001_000019_gtFine_labelIds.png"]  # fmt: skip
    assert "leftImg8bit_sequence/train/simburg/simburg_000000_000048_leftImg8bit.png" in hashes
    other = S.generate({**TINY, "seed": 1}, tmp_path / "c")
    assert tree_hashes(other) != hashes
    ds = CityscapesSequences(a, "train", "eval", horizon="mid", image_size=(64, 64))
    assert [int(x) for x in ds[0]["context_frame_ids"]] == [8, 11, 14, 17]  # simburg, annotated frame 26


def test_frames_show_the_street_classes_and_the_hood_is_the_only_ignored_label():
    cfg = S.SyntheticCityConfig.from_dict({**TINY, "num_sequences": {"train": 4, "val": 0}})
    total = np.zeros(256)
    for index in range(4):
        for t, (rgb, lab) in enumerate(S.render_snippet(cfg, "train", index)):
            assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8 and lab.shape == (64, 64)
            if t % 5 == 0:
                total += np.bincount(LABEL_ID_TO_TRAIN_ID[lab].ravel(), minlength=256)
                hood = lab == LABEL_IDS["ego vehicle"]
                assert hood[-3:].all() and not hood[:40].any()  # the ego vehicle's hood: the bottom rows only
                assert set(np.unique(lab[~hood])) <= set(TRAIN_ID_TO_LABEL_ID)  # everything else is a class
    present = {c for c in range(19) if total[c] > 0}
    names = {CLASS_NAMES[c] for c in present}
    assert {"road", "sidewalk", "building", "pole", "traffic sign", "vegetation", "sky", "person", "car"} <= names
    assert len(present & set(MOVING_CLASS_IDS)) >= 3


def test_default_world_statistics_are_in_the_documented_ranges():
    """docs/data.md: motion per context step, sizes and entries in patches of the shipped 8-px backbone."""
    cfg = S.default_config()
    stats = S.motion_statistics(cfg, patch_size=8)  # every snippet of the default world, from the plans (~5 s)
    print(S.format_statistics(stats))
    static, objects = stats["static"], stats["objects"]
    assert stats["grid"] == [16, 16]
    assert static["median"] <= 1.0 and 1.5 <= static["p90"] <= 3.0 and static["share_gt_8"] == 0
    assert objects["median"] <= 1.0 and 2.5 <= objects["p99"] <= 8 and objects["share_gt_8"] < 0.01
    assert stats["enter_or_leave_share"] < 0.15 and stats["in_view_share"] > 0.95
    assert 0.75 < stats["visible_share"] < 0.95  # the rest was hidden behind something nearer (docs/data.md)
    sizes = stats["object_size_cells"]
    assert sizes["car"]["median_width"] >= 4
    assert sizes["person"]["median_width"] >= 1 and sizes["person"]["median_height"] >= 3


def test_another_ego_path_keeps_the_street_and_the_objects():
    """A counterfactual drive: only the camera's path changes (separate random streams)."""
    cfg = S.default_config()
    logged = S.plan_of(cfg, "val", 3)
    stop = S.plan_of(cfg, "val", 3, ego_speed=np.zeros(S.SNIPPET_LENGTH))
    assert not np.allclose(logged.camera_z, stop.camera_z) and np.all(stop.camera_z == 0)
    assert [(o.kind, o.width) for o in logged.objects] == [(o.kind, o.width) for o in stop.objects]
    assert all(np.array_equal(a.z, b.z) and np.array_equal(a.x, b.x) for a, b in zip(logged.objects, stop.objects))
    assert np.array_equal(logged.street.segments[1], stop.street.segments[1])


def test_label_all_frames_writes_every_frame_label_for_the_reader(tmp_path):
    root = S.generate(
        {**TINY, "num_sequences": {"train": 1, "val": 0}, "label_all_frames": True}, tmp_path / "w"
    )
    assert len(list((root / "gtFine_sequence/train/synthtown").iterdir())) == 30
    assert len(list((root / "gtFine/train/synthtown").iterdir())) == 1  # still one annotated frame
    ds = CityscapesSequences(root, "train", "forecasting", image_size=(64, 128))
    assert len(ds) == 1 and all(ds[0]["has_label"] for _ in range(5))


def test_rerun_with_same_config_does_nothing(tmp_path, capsys):
    root = S.generate(TINY, tmp_path / "w")
    stamps = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    assert S.ensure_synthetic(root, TINY, verbose=True) == root
    assert "nothing to do" in capsys.readouterr().out
    assert stamps == {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    marker = json.loads((root / S.MARKER).read_text())
    assert marker["config"] == S.SyntheticCityConfig.from_dict(TINY).to_dict()


def test_different_config_at_same_root_raises(tmp_path):
    root = S.generate(TINY, tmp_path / "w")
    with pytest.raises(
        DatasetError, match=r"w already holds .*seed: 0 \(on disk\) != 7.*another root.*delete"
    ):
        S.ensure_synthetic(root, {**TINY, "seed": 7})


def test_tree_without_marker_is_not_a_finished_world(tmp_path):
    root = S.generate(TINY, tmp_path / "w")
    (root / S.MARKER).unlink()
    with pytest.raises(DatasetError, match="no completion marker"):
        S.ensure_synthetic(root, TINY)


def test_killed_run_leaves_no_finished_looking_tree_and_is_cleaned_up(tmp_path):
    root = tmp_path / "w"
    big = {**TINY, "num_sequences": {"train": 400, "val": 0}}
    code = f"from df3.data.synthetic import generate; generate({big!r}, {str(root)!r})"
    proc = subprocess.Popen([sys.executable, "-c", code])
    tmp = root.parent / f"w.tmp-{proc.pid}"
    deadline = time.time() + 60
    while not any(tmp.glob("leftImg8bit_sequence/train/*/*.png")) and time.time() < deadline:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert tmp.is_dir() and not root.exists()  # killed halfway: only the temporary folder is left
    with pytest.raises(DatasetError, match="missing"):
        CityscapesSequences(root, "train", "segmentation")
    S.ensure_synthetic(root, TINY)
    assert not tmp.exists() and (root / S.MARKER).is_file()


def test_unknown_key_is_named():
    with pytest.raises(ValueError, match=r"\['egospeed'\].*ego_speed"):
        S.SyntheticCityConfig.from_dict({"egospeed": [0, 1]})


def test_cli_writes_and_reports_motion(tmp_path, capsys):
    synth_cli.main(
        [f"root={tmp_path / 'cli'}", "num_sequences.train=2", "num_sequences.val=1", "image_size=[64,64]"]
    )
    out = capsys.readouterr().out
    assert "wrote 3 snippets" in out and "per-cell displacement per context step" in out
    assert os.path.isfile(tmp_path / "cli" / S.MARKER)


def test_each_world_gets_its_own_default_folder_so_another_seed_never_clashes():
    from hydra import compose, initialize_config_dir

    from df3.config import CONF_DIR

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        default = compose("train", overrides=["experiment=demo", "paths.data_dir=/d"])
        other = compose("train", overrides=["experiment=demo", "paths.data_dir=/d", "data.synthetic.seed=3"])
    world = S.SyntheticCityConfig.from_dict(default.data.synthetic)
    assert default.data.root == f"/d/{S.world_dir_name(world)}" != other.data.root
    # equal configs however written share a folder; df3-synth's default root is the one df3-train reads
    assert S.world_id(world.to_dict()) == S.world_id({**world.to_dict(), "ego_speed": tuple(world.ego_speed)})
    assert synth_cli.parse([])[1]["root"] == f"data/{S.world_dir_name(world)}"


def test_equal_configs_written_in_another_key_order_give_the_same_world():
    """world_id ignores key order, so the plan must too (a config round-tripped through sorted JSON once drew other
    object classes: the warp ceilings rebuilt the world that way)."""
    cfg = S.default_config()
    shuffled = S.SyntheticCityConfig.from_dict({**cfg.to_dict(),
                                                "class_weights": dict(sorted(cfg.class_weights.items()))})
    assert list(shuffled.class_weights) != list(cfg.class_weights) and S.world_id(shuffled) == S.world_id(cfg)
    a, b = S.plan_of(cfg, "val", 0), S.plan_of(shuffled, "val", 0)
    assert [(o.kind, o.width) for o in a.objects] == [(o.kind, o.width) for o in b.objects]
