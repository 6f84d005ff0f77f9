"""Depth and normals beside the labels (df3.data.depth_normals): the official disparity + camera format gives back
the depth it was made from within the 1/256-px quantisation, the synthetic world writes the renderer's exact depth
and normals, normals point the right way on the world's planes, and bad files are named."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from df3.data.depth_normals import (
    DEPTH_CAP_M,
    camera_name,
    camera_record,
    decode_normals,
    disparity_name,
    disparity_tolerance,
    encode_disparity,
    encode_normals,
    normals_name,
    read_camera,
    read_disparity_depth,
    read_normals,
    write_png,
)
from df3.data.errors import DatasetError
from df3.data.synthetic import SyntheticCityConfig, generate, renderer_of
from df3.data.synthetic.geometry import BILLBOARD, FACADE_SURFACE, GROUND, HOOD, SKY
from df3.data.synthetic.plan import ANNOTATED_INDEX
from df3.data.synthetic.write import BASELINE_M

CFG = SyntheticCityConfig.from_dict({"image_size": [64, 64], "num_sequences": {"train": 1, "val": 0}})
BASELINE, FX = 0.209313, 2262.52  # Cityscapes' camera


def test_official_disparity_gives_back_its_depth_within_the_quantisation(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(2.0, DEPTH_CAP_M, (32, 48))
    depth[0, :4] = [np.inf, np.nan, 0.0, DEPTH_CAP_M + 1]  # sky, nothing, nothing, beyond the cap: invalid
    write_png(tmp_path / "d.png", encode_disparity(depth, BASELINE, FX))
    (tmp_path / "c.json").write_text(json.dumps(camera_record(BASELINE, FX, FX, 1024.0, 512.0)))
    back = read_disparity_depth(tmp_path / "d.png", tmp_path / "c.json")
    valid = np.isfinite(depth) & (depth > 0) & (depth <= DEPTH_CAP_M)
    assert (back[~valid] == 0).all() and (back[valid] > 0).all()
    assert (np.abs(back[valid] - depth[valid]) <= disparity_tolerance(depth[valid], BASELINE, FX)).all()
    # the tolerance is the quantisation's: a coarser code (1/128 px) breaks it
    coarse = np.round(BASELINE * FX / depth[valid] * 128) / 128
    assert (np.abs(BASELINE * FX / coarse - depth[valid]) > disparity_tolerance(depth[valid], BASELINE, FX)).any()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return generate(CFG, tmp_path_factory.mktemp("dense") / "world")


def annotated(world, kind: str, name) -> object:
    return world / kind / "train" / "synthtown" / name("synthtown", "000000", ANNOTATED_INDEX)


def test_the_world_writes_the_renderers_depth_and_normals(world):
    f = renderer_of(CFG, "train", 0).frame(ANNOTATED_INDEX)
    depth = read_disparity_depth(annotated(world, "disparity", disparity_name), annotated(world, "camera", camera_name))
    baseline, fx = read_camera(annotated(world, "camera", camera_name))
    assert (baseline, fx) == (BASELINE_M, CFG.focal * CFG.image_size[1])
    invalid = np.isin(f["surface"], (SKY, HOOD)) | (f["depth"] > DEPTH_CAP_M)
    assert (depth[invalid] == 0).all() and (depth[~invalid] > 0).all()
    assert invalid.any() and (~invalid).mean() > 0.5
    true = f["depth"][~invalid]
    assert (np.abs(depth[~invalid] - true) <= disparity_tolerance(true, baseline, fx)).all()
    normals = read_normals(annotated(world, "normals", normals_name), size=tuple(CFG.image_size))
    length = np.linalg.norm(normals, axis=-1)
    assert np.allclose(length[~np.isin(f["surface"], (SKY, HOOD))], 1, atol=1e-5)
    assert (length[np.isin(f["surface"], (SKY, HOOD))] == 0).all()


def test_normals_point_the_right_way_on_the_worlds_planes(world):
    f = renderer_of(CFG, "train", 0).frame(ANNOTATED_INDEX)
    n = read_normals(annotated(world, "normals", normals_name))
    W = CFG.image_size[1]
    left = np.zeros(f["surface"].shape, bool)
    left[:, : W // 2] = True
    expected = {"road": (f["surface"] == GROUND, (0, -1, 0)),  # up: -y in the camera frame
                "left facade": ((f["surface"] == FACADE_SURFACE) & left, (1, 0, 0)),  # facing the street: +x
                "right facade": ((f["surface"] == FACADE_SURFACE) & ~left, (-1, 0, 0)),
                "billboard": (f["surface"] == BILLBOARD, (0, 0, -1))}  # facing the camera: -z
    for name, (where, direction) in expected.items():
        assert where.any(), name
        cos = n[where] @ np.asarray(direction, np.float32)
        assert cos.min() > 0.999, name  # 8-bit encoding: within a degree or so
    # towards the camera: every plane's normal points against the ray through its pixel
    H = CFG.image_size[0]
    rays = np.stack([*np.meshgrid(np.arange(W) + 0.5 - W / 2, np.arange(H) + 0.5 - 0.42 * H, indexing="xy"),
                     np.full((H, W), CFG.focal * W)], -1)  # (u - cx, v - cy, f): the ray through each pixel
    valid = np.linalg.norm(n, axis=-1) > 0
    assert ((n * rays).sum(-1)[valid] <= 1e-6).all()


def test_normals_encode_and_decode():
    n = np.array([[[0.0, -1.0, 0.0], [0.6, 0.0, -0.8], [0.0, 0.0, 0.0]]], np.float32)
    c = encode_normals(n)
    assert c[0, 2].tolist() == [0, 0, 0] and c[0, 0].tolist() == [128, 0, 128]
    back = decode_normals(c)
    assert np.allclose(back[0, :2], n[0, :2], atol=2 / 255) and (back[0, 2] == 0).all()


def test_bad_depth_and_normals_files_are_named(tmp_path):
    write_png(tmp_path / "eight.png", np.zeros((4, 4), np.uint8))
    (tmp_path / "c.json").write_text(json.dumps(camera_record(BASELINE, FX, FX, 2.0, 2.0)))
    with pytest.raises(DatasetError, match=r"eight\.png is uint8 .* expected a 16-bit"):
        read_disparity_depth(tmp_path / "eight.png", tmp_path / "c.json")
    with pytest.raises(DatasetError, match=r"cannot read disparity .*missing\.png: the file does not exist"):
        read_disparity_depth(tmp_path / "missing.png", tmp_path / "c.json")
    record = camera_record(BASELINE, FX, FX, 2.0, 2.0)
    del record["extrinsic"]["baseline"]
    (tmp_path / "nobase.json").write_text(json.dumps(record))
    with pytest.raises(DatasetError, match=r"nobase\.json has no positive extrinsic\.baseline"):
        read_camera(tmp_path / "nobase.json")
    with pytest.raises(DatasetError, match=r"camera file .*absent\.json does not exist"):
        read_camera(tmp_path / "absent.json")
    write_png(tmp_path / "n.png", np.full((4, 6, 3), 128, np.uint8))
    with pytest.raises(DatasetError, match=r"n\.png is 4x6 \(HxW\), its frame 4x4"):
        read_normals(tmp_path / "n.png", size=(4, 4))
    cv2.imwrite(str(tmp_path / "gray.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(DatasetError, match="expected 8-bit RGB"):
        read_normals(tmp_path / "gray.png")


def test_the_reader_gives_the_labelled_frames_depth_and_normals_as_it_gives_the_label(world, tmp_path):
    from df3.data.cityscapes import CityscapesSequences

    f = renderer_of(CFG, "train", 0).frame(ANNOTATED_INDEX)
    plain = CityscapesSequences(world, "train", "segmentation", image_size=(64, 64), augment=False,
                                targets=("depth", "normals"))[0]
    assert plain["depth"].shape == (64, 64) and plain["normals"].shape == (3, 64, 64)
    sky = (plain["label"] == 10).numpy()  # trainId 10: sky
    assert (plain["depth"].numpy()[sky] == 0).all() and (plain["normals"].numpy()[:, sky] == 0).all()
    road = (f["surface"] == GROUND) & (f["depth"] <= DEPTH_CAP_M)
    assert road.any() and np.allclose(plain["depth"].numpy()[road], f["depth"][road], rtol=0.02)
    flipped = CityscapesSequences(world, "train", "segmentation", image_size=(64, 64), augment=True, flip_prob=1.0,
                                  crop_scale=(1.0, 1.0), targets=("depth", "normals"))[0]
    assert torch.equal(flipped["depth"], plain["depth"].flip(-1))
    assert torch.equal(flipped["normals"][0], -plain["normals"][0].flip(-1))  # the left facade now on the right
    assert torch.equal(flipped["normals"][1:], plain["normals"][1:].flip(-1))
    # an annotated frame without its disparity is refused at index time, naming the file
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(world, broken)
    victim = annotated(broken, "disparity", disparity_name)
    victim.unlink()
    with pytest.raises(DatasetError, match=f"lacks {victim}"):
        CityscapesSequences(broken, "train", "segmentation", image_size=(64, 64), targets=("depth",))
    assert len(CityscapesSequences(broken, "train", "segmentation", image_size=(64, 64))) == 1  # no target: fine
    write_png(victim, np.zeros((64, 64), np.uint8))  # an 8-bit disparity: named when read
    with pytest.raises(DatasetError, match="expected a 16-bit"):
        CityscapesSequences(broken, "train", "segmentation", image_size=(64, 64), targets=("depth",))[0]


def test_the_per_cell_ceiling_of_depth_and_normals():
    from df3.eval.ceiling import dense_cell_ceilings

    world = SyntheticCityConfig.from_dict({"image_size": [64, 64], "num_sequences": {"train": 0, "val": 2}})
    exact = dense_cell_ceilings(world, "val", 2, patch=1)  # one pixel per cell: the exact maps themselves
    assert exact["depth"]["abs_rel"] < 1e-6 and exact["depth"]["delta1"] == 100.0
    assert exact["normals"]["mean_angle"] < 0.1 and exact["normals"]["within_11_25"] == 100.0
    cells = dense_cell_ceilings(world, "val", 2, patch=8)  # 8-px cells lose the detail within a cell
    assert 0 < cells["depth"]["abs_rel"] < 0.3 and cells["normals"]["within_11_25"] < 100.0
