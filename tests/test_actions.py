"""Action-conditioned forecasting (df3.actions, docs/actions.md): actions in Cityscapes' vehicle files, the paper's
forecaster untouched by the extension, the ego-flow field, counterfactual drives, imagining K candidate actions,
the stream and df3-predict."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import tiny_backbone
from df3.actions.forecaster import ActionConditionedForecaster
from df3.data import synthetic as S
from df3.data.cityscapes import CityscapesSequences
from df3.data.errors import DatasetError
from df3.data.vehicle import (
    FPS,
    VEHICLE_KEYS,
    OdometryError,
    read_odometry,
    read_vehicle,
    stream_actions,
    vehicle_path,
)
from df3.deploy.planner import CostMapPlanner
from df3.forecaster import DF3Forecaster
from df3.fusion.warp import warp
from test_data_cityscapes import SNIPPETS, write_tree
from test_stream import moving_shapes, save_forecasting_checkpoint, tiny_cfg

GOLDEN = Path(__file__).parent / "golden" / "forecaster_before_actions.json"
FUSION = {"name": "warp_xcorr", "radii": [1, 2]}
TINY_WORLD = {"num_sequences": {"train": 1, "val": 1}, "image_size": [64, 64], "label_all_frames": True,
              "num_objects": [2, 3]}


# --------------------------------------------------------------------------------------------------------
# the paper's forecaster is the model before actions; the extension starts as it
# --------------------------------------------------------------------------------------------------------
def seeded_forecasts(forecaster_cls, backbone_fn, **kwargs) -> dict:
    """Seeded forecasts (forward, rollout, forward_all) and state-dict keys of a perturbed tiny forecaster.

    tests/golden/forecaster_before_actions.json holds this function's output at commit c0c40c2, before action
    conditioning existed (run with that commit's src/ on the path)."""
    bb = backbone_fn("dinov3", context_layer=2, seed=0)
    out = {}
    for attn in ("joint", "frame"):
        torch.manual_seed(1)
        fc = forecaster_cls(bb, (64, 64), fusion=FUSION, context_attention=attn, **kwargs).eval()
        g = torch.Generator().manual_seed(2)
        with torch.no_grad():
            for p in fc.trainable_parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
            ctx = torch.randn(2, 4, fc.num_tokens, bb.embed_dim, generator=g)
            f1 = fc(ctx)
            f3 = fc.rollout(ctx, 3)
            fa, _ = fc.forward_all(torch.cat([ctx, f1[:, None]], 1))
        out[attn] = {k: [float(v.double().sum()), float(v.double().abs().sum()),
                         [float(x) for x in v.flatten()[::997][:8]]]
                     for k, v in (("forward", f1), ("rollout", f3), ("forward_all", fa))}
        out[attn]["keys"] = sorted(fc.state_dict())
    return out


def test_the_paper_forecaster_is_the_model_before_actions():
    golden = json.loads(GOLDEN.read_text())
    now = seeded_forecasts(DF3Forecaster, tiny_backbone)
    for attn in ("joint", "frame"):
        assert now[attn]["keys"] == golden[attn]["keys"]  # a checkpoint of the old model loads strictly
        for key in ("forward", "rollout", "forward_all"):
            total, absolute, values = golden[attn][key]
            assert now[attn][key][0] == pytest.approx(total, rel=1e-5, abs=1e-3)
            assert now[attn][key][1] == pytest.approx(absolute, rel=1e-6)
            assert now[attn][key][2] == pytest.approx(values, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("context_attention", ["joint", "frame"])
def test_a_new_action_model_starts_as_the_observation_only_model(context_attention):
    bb = tiny_backbone("dinov3", context_layer=2)
    torch.manual_seed(1)
    off = DF3Forecaster(bb, (64, 64), fusion=FUSION, context_attention=context_attention).eval()
    torch.manual_seed(1)
    on = ActionConditionedForecaster(bb, (64, 64), fusion=FUSION, context_attention=context_attention).eval()
    shared = off.state_dict()
    assert all(torch.equal(v, on.state_dict()[k]) for k, v in shared.items())  # drawn as the paper's model
    assert sorted(set(on.state_dict()) - set(shared)) == ["ego_flow.field"]
    ctx = torch.randn(2, 4, off.num_tokens, 64)
    actions = 3 * torch.rand(2, 4, 2)
    with torch.no_grad():
        assert torch.equal(on.rollout(ctx, 3, actions[:, :3]), off.rollout(ctx, 3))  # zero-init: exactly
        frames = torch.cat([ctx, ctx[:, -1:]], 1)
        assert torch.equal(on.forward_all(frames, actions)[0], off.forward_all(frames)[0])


def test_action_errors_name_the_key():
    bb = tiny_backbone("dinov3", context_layer=2)
    on = ActionConditionedForecaster(bb, (64, 64), fusion=FUSION)
    ctx = torch.randn(1, 4, on.num_tokens, 64)
    with pytest.raises(ValueError, match="model=df3_actions\\) needs the action.*data.actions=true"):
        on(ctx)
    with pytest.raises(ValueError, match=r"actions of shape \(1, 2, 2\), expected \(1, 3, 2\)"):
        on.rollout(ctx, 3, torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="fusion=concat has none"):
        ActionConditionedForecaster(bb, (64, 64), fusion={"name": "concat"})
    with pytest.raises(ValueError, match="fusion=xcorr has none"):
        ActionConditionedForecaster(bb, (64, 64), fusion={"name": "xcorr"})
    with pytest.raises(ValueError, match=r"model.action_scale=\[1.0\]: expected 2 positive values"):
        ActionConditionedForecaster(bb, (64, 64), fusion=FUSION, action_scale=[1.0])
    with pytest.raises(ValueError, match="known flow is added to a warp branch, but fusion=concat has none"):
        DF3Forecaster(bb, (64, 64), fusion={"name": "concat"})(ctx, known_flow=torch.zeros(1, 16, 2))


# --------------------------------------------------------------------------------------------------------
# the action moves the forecast
# --------------------------------------------------------------------------------------------------------
def test_the_ego_flow_field_moves_the_forecast_by_the_action_times_the_field():
    """A constructed case on a world of pure ego motion in token space (content scrolls one cell per frame):
    every learned flow and residual zero, the gate open, and the field 0.5 cells per unit of displacement /
    action_scale in x at every cell: the forecast is f_T moved by displacement / 2 m x 0.5 cells, exactly the flow
    the field and the action give, and by none at a stop."""
    bb = tiny_backbone("dinov3", context_layer=2)
    torch.manual_seed(0)
    fc = ActionConditionedForecaster(bb, (64, 256), fusion={"name": "warp", "gate_init": 30.0}).eval()
    h, w = fc.grid
    with torch.no_grad():
        for layer in (fc.fusion.warp.mlp_flow.fc1, fc.fusion.warp.mlp_flow.fc2):
            layer.weight.zero_()
            layer.bias.zero_()
        fc.ego_flow.field[0, :, 0] = 0.5 / fc.ego_flow.GAIN  # dx per unit of displacement / 2 m
    canvas = F.avg_pool2d(torch.randn(1, 64, h, w + 8), (1, 3), 1, (0, 1))
    frames = torch.stack([canvas[..., 4 - t: 4 - t + w] for t in range(4)], 1)
    ctx = torch.cat([torch.randn(1, 4, fc.num_prefix, 64), frames.flatten(3).transpose(2, 3)], 2)
    last = frames[:, -1]  # [1, C, h, w]
    for displacement in (0.0, 1.0, 3.0):
        with torch.no_grad():
            patch = fc(ctx, torch.tensor([[displacement, 0.0]]))[:, fc.num_prefix:].transpose(1, 2).unflatten(2, (h, w))
        dx = displacement / 2.0 * 0.5
        expected = warp(last, torch.tensor([dx, 0.0]).view(1, 2, 1, 1).expand(1, 2, h, w))
        assert torch.allclose(patch, expected, atol=1e-4)  # the gate is sigmoid(30): open to float precision
    assert not torch.allclose(expected, last, atol=1e-2)  # and 0.75 cells is a visible shift


# --------------------------------------------------------------------------------------------------------
# imagine before acting
# --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rollout_warp", ["chain", "anchor"])
@pytest.mark.parametrize("context_attention", ["joint", "frame"])
def test_k_candidate_scoring_equals_k_separate_forecasts(rollout_warp, context_attention):
    bb = tiny_backbone("dinov3", context_layer=2)
    torch.manual_seed(3)
    fc = ActionConditionedForecaster(bb, (64, 64), fusion=FUSION, context_attention=context_attention,
                                     rollout_warp=rollout_warp).eval()
    with torch.no_grad():
        for p in fc.trainable_parameters():
            p.add_(0.05 * torch.randn_like(p))
    ctx = torch.randn(2, 4, fc.num_tokens, 64)
    candidates = 4 * torch.rand(2, 5, 3, 2)  # B = 2 contexts, K = 5 candidates, 3 steps
    with torch.no_grad():
        many = fc.rollout_candidates(ctx, candidates)
        separate = torch.stack([fc.rollout(ctx, 3, candidates[:, k]) for k in range(5)], 1)
    assert many.shape == (2, 5, 3, fc.num_tokens, 64)
    assert torch.allclose(many, separate, atol=1e-5)
    assert not torch.allclose(separate[:, 0], separate[:, 1], atol=1e-3)  # the candidates differ

    passes = []
    context_kvs = fc.context_kvs
    fc.context_kvs = lambda *a, **k: passes.append(1) or context_kvs(*a, **k)
    with torch.no_grad():
        fc.rollout_candidates(ctx, candidates[:, :, :1])
    shared = len(passes)
    with torch.no_grad():
        for k in range(5):
            fc.rollout(ctx, 1, candidates[:, k, :1])
    # one context pass for all K (joint: the T frames together; frame: each frame alone, then cached), K passes apart
    assert shared == (1 if context_attention == "joint" else 4)
    assert len(passes) - shared == 5 * shared


# --------------------------------------------------------------------------------------------------------
# actions in the data
# --------------------------------------------------------------------------------------------------------
def odometry_of(frame: int) -> tuple[float, float]:
    return 4.0 + 0.25 * (frame % 11), 0.02 * ((frame % 5) - 2)  # m/s, rad/s


def write_vehicles(root: Path, split: str = "val", skip: int | None = None) -> Path:
    """Cityscapes' vehicle files, real key names, for every frame of SNIPPETS."""
    for city, seq, a in SNIPPETS:
        for f in range(a - 19, a + 11):
            if f == skip:
                continue
            speed, yaw = odometry_of(f)
            path = vehicle_path(root, split, city, seq, f)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"gpsHeading": 147.35, "gpsLatitude": 50.78, "gpsLongitude": 6.08,
                                        "outsideTemperature": 14.5, "speed": speed, "yawRate": yaw}))
    return root


def expected_actions(ids: list[int]) -> np.ndarray:
    return np.array([[sum(odometry_of(f)[i] for f in range(a, b)) / 17.0 for i in (0, 1)]
                     for a, b in zip(ids[:-1], ids[1:])])


@pytest.fixture(scope="module")
def vehicle_tree(tmp_path_factory) -> Path:
    return write_vehicles(write_tree(tmp_path_factory.mktemp("cityscapes_vehicle")))


def test_vehicle_json_is_read_from_a_cityscapes_layout_tree(vehicle_tree):
    for horizon, steps in (("short", 4), ("mid", 6)):
        ds = CityscapesSequences(vehicle_tree, "val", "eval", horizon=horizon, image_size=(32, 64), actions=True)
        for item in (ds[0], ds[3]):
            ids = item["context_frame_ids"].tolist() + item["target_frame_ids"].tolist()
            assert item["actions"].shape == (steps, 2) and item["actions"].dtype == torch.float32
            assert np.allclose(item["actions"].numpy(), expected_actions(ids), atol=1e-5)
    torch.manual_seed(0)
    ds = CityscapesSequences(vehicle_tree, "val", "forecasting", image_size=(32, 64), actions=True, num_targets=3)
    strides = set()
    for _ in range(12):  # strides 2, 3, 4 span 2, 3, 4 frames per step: the displacement sums over them
        item = ds[2]
        ids = item["context_frame_ids"].tolist() + item["target_frame_ids"].tolist()
        strides.add(item["stride"])
        assert item["actions"].shape == (6, 2)
        assert np.allclose(item["actions"].numpy(), expected_actions(ids), atol=1e-5)
    assert len(strides) > 1
    assert "actions" not in CityscapesSequences(vehicle_tree, "val", "eval", horizon="short", image_size=(32, 64))[0]
    assert read_vehicle(vehicle_path(vehicle_tree, "val", "aachen", "000000", 3)) == pytest.approx(odometry_of(3))
    assert set(json.loads(vehicle_path(vehicle_tree, "val", "aachen", "000000", 3).read_text())) == set(VEHICLE_KEYS)


def test_target_strides_draw_the_forecast_steps_stride_apart_from_the_contexts(vehicle_tree):
    """data.target_strides: the context keeps its stride, the forecast steps take their own, and each step's action
    spans the frames it covers, so the forecast step's displacement differs from the context's (the drive changes)."""
    torch.manual_seed(0)
    ds = CityscapesSequences(vehicle_tree, "val", "forecasting", image_size=(32, 64), actions=True, num_targets=2,
                             target_strides=(2, 4))
    pairs = set()
    for _ in range(16):
        item = ds[1]
        context, targets = item["context_frame_ids"].tolist(), item["target_frame_ids"].tolist()
        behind, ahead = context[1] - context[0], targets[0] - context[-1]
        assert all(b - a == behind for a, b in zip(context, context[1:])) and behind == item["stride"]
        assert ahead in (2, 4) and targets[1] - targets[0] == ahead
        assert np.allclose(item["actions"].numpy(), expected_actions(context + targets), atol=1e-5)
        pairs.add((behind, ahead))
    assert any(b != a for b, a in pairs)
    with pytest.raises(ValueError, match=r"data.target_strides=\[9\] .*do not fit a 30-frame snippet"):
        CityscapesSequences(vehicle_tree, "val", "forecasting", image_size=(32, 64), num_targets=2, target_strides=(9,))


def test_a_horizontal_flip_turns_the_other_way(vehicle_tree):
    kw = dict(image_size=(32, 64), actions=True, augment=True, crop_scale=(1.0, 1.0), num_targets=1)
    plain = CityscapesSequences(vehicle_tree, "val", "forecasting", flip_prob=0.0, **kw)
    mirrored = CityscapesSequences(vehicle_tree, "val", "forecasting", flip_prob=1.0, **kw)
    torch.manual_seed(5)
    a = plain[1]
    torch.manual_seed(5)
    b = mirrored[1]
    assert torch.equal(a["context_frame_ids"], b["context_frame_ids"])
    assert torch.equal(a["actions"][:, 0], b["actions"][:, 0]) and torch.equal(a["actions"][:, 1], -b["actions"][:, 1])


def test_missing_vehicle_files_are_named(tmp_path):
    root = write_vehicles(write_tree(tmp_path / "cs"), skip=9)  # aachen frames 0..29: frame 9 has no vehicle file
    with pytest.raises(DatasetError, match=r"data.actions=true.*aachen_000000.*first .*aachen_000000_000009_vehicle"
                                           r"\.json"):
        CityscapesSequences(root, "val", "eval", horizon="mid", image_size=(32, 64), actions=True)
    skipped = CityscapesSequences(root, "val", "eval", horizon="mid", image_size=(32, 64), actions=True,
                                  missing="skip")
    assert len(skipped) == len(SNIPPETS) - 2  # both aachen snippets (frames 0..29 of sequences 0 and 1) lack it
    assert len(CityscapesSequences(root, "val", "eval", horizon="mid", image_size=(32, 64))) == len(SNIPPETS)
    path = vehicle_path(root, "val", "aachen", "000000", 10)
    path.write_text(json.dumps({"speed": 3.0}))
    with pytest.raises(OdometryError, match=r"aachen_000000_000010_vehicle.json has no key 'yawRate'"):
        read_vehicle(path)


def test_the_synthetic_world_writes_its_cameras_odometry(tmp_path):
    cfg = S.SyntheticCityConfig.from_dict(TINY_WORLD)
    root = S.generate(cfg, tmp_path / "w")
    city, seq, start = S.snippet_location(cfg, "val", 0)
    plan = S.plan_of(cfg, "val", 0)
    for t in range(30):
        record = json.loads(vehicle_path(root, "val", city, seq, start + t).read_text())
        assert set(record) == set(VEHICLE_KEYS) and record["yawRate"] == 0.0
        assert record["speed"] == pytest.approx(plan.ego_speed[t] * FPS)  # m/s at 17 fps
    item = CityscapesSequences(root, "val", "eval", horizon="mid", image_size=(64, 64), actions=True)[0]
    ids = [i - start for i in item["context_frame_ids"].tolist() + item["target_frame_ids"].tolist()]
    assert np.allclose(item["actions"][:, 0].numpy(), np.diff(plan.camera_z[ids]), atol=1e-5)  # metres per step
    assert torch.all(item["actions"][:, 1] == 0)

    # a world written before df3 wrote odometry gets the same files added; a read-only root is never written
    before = {p.relative_to(root): p.read_bytes() for p in (root / "vehicle_sequence").rglob("*.json")}
    shutil.rmtree(root / "vehicle_sequence")
    S.ensure_synthetic(root, cfg, write=False)
    assert not (root / "vehicle_sequence").exists()
    with pytest.raises(DatasetError, match="lacks .* vehicle file.*df3-synth root="):
        CityscapesSequences(root, "val", "eval", horizon="mid", image_size=(64, 64), actions=True)
    S.ensure_synthetic(root, cfg)
    after = {p.relative_to(root): p.read_bytes() for p in (root / "vehicle_sequence").rglob("*.json")}
    assert after == before and len(after) == 2 * 30


def test_counterfactual_drives_change_only_the_future(tmp_path):
    cfg = S.SyntheticCityConfig.from_dict({**TINY_WORLD, "num_sequences": {"train": 0, "val": 1}})
    root = S.generate(cfg, tmp_path / "w")
    out = S.write_counterfactuals(cfg, root, horizons=("short",))
    d = S.divergence_frame("short")
    assert d == 16
    city, seq, start = S.snippet_location(cfg, "val", 0)

    def files(alt: str, kind: str, suffix: str) -> list[bytes]:
        folder = S.counterfactual_root(root, "short", alt) / kind / "val" / city
        return [(folder / f"{city}_{seq}_{start + t:06d}_{suffix}").read_bytes() for t in range(30)]

    world = {kind: [(root / kind / "val" / city / f"{city}_{seq}_{start + t:06d}_{sfx}").read_bytes()
                    for t in range(30)] for kind, sfx in (("leftImg8bit_sequence", "leftImg8bit.png"),
                                                          ("gtFine_sequence", "gtFine_labelIds.png"),
                                                          ("vehicle_sequence", "vehicle.json"))}
    for kind, sfx in (("leftImg8bit_sequence", "leftImg8bit.png"), ("gtFine_sequence", "gtFine_labelIds.png"),
                      ("vehicle_sequence", "vehicle.json")):
        assert files("logged", kind, sfx) == world[kind]  # the logged drive is the world's own snippet
        for alt in ("stop", "double"):
            drive = files(alt, kind, sfx)
            cut = d if kind == "vehicle_sequence" else d + 1  # speed[d] is the motion after frame d
            assert drive[:cut] == world[kind][:cut]  # the context and everything before the divergence: same bytes
            assert drive[d + 3:] != world[kind][d + 3:]  # the future: another camera path
    speeds = {alt: S.plan_of(cfg, "val", 0, S.alternative_speed(S.plan_of(cfg, "val", 0).ego_speed, alt, d,
                                                                  cfg.ego_accel[1])).ego_speed
              for alt in ("logged", "stop", "double")}
    assert np.allclose(speeds["double"][d:], 2 * speeds["logged"][d:])
    assert np.all(np.diff(speeds["stop"][d - 1:]) < 0) and np.all(speeds["stop"][d:] < speeds["logged"][d:])
    assert np.allclose(np.diff(speeds["stop"][d - 1:]), -cfg.ego_accel[1])  # the world's hardest braking
    hard = S.alternative_speed(speeds["logged"], "stop", d, 1.0)
    assert np.all(hard[d:] == 0) and np.array_equal(hard[:d], speeds["logged"][:d])  # ...down to a standstill
    kw = dict(image_size=(64, 64), actions=True)
    logged = CityscapesSequences(S.counterfactual_root(root, "short", "logged"), "val", "eval", horizon="short",
                                 **kw)[0]
    stop = CityscapesSequences(S.counterfactual_root(root, "short", "stop"), "val", "eval", horizon="short", **kw)[0]
    assert torch.equal(logged["frames"], stop["frames"]) and torch.equal(logged["actions"][:3], stop["actions"][:3])
    assert stop["actions"][3, 0] < logged["actions"][3, 0]  # the forecast step: braking covers less ground
    assert S.write_counterfactuals(cfg, root, horizons=("short",)) == out  # idempotent
    with pytest.raises(DatasetError, match="holds another counterfactual set.*divergence"):
        S.write_counterfactuals(cfg, root, horizons=("short", "mid"))


# --------------------------------------------------------------------------------------------------------
# odometry for a stream
# --------------------------------------------------------------------------------------------------------
def test_odometry_from_a_vehicle_folder_or_a_csv(tmp_path):
    folder = tmp_path / "vehicle"
    folder.mkdir()
    rows = [odometry_of(f) for f in range(6)]
    for i, (speed, yaw) in enumerate(rows):
        (folder / f"x_000000_{i:06d}_vehicle.json").write_text(json.dumps({"speed": speed, "yawRate": yaw}))
    table = tmp_path / "odometry.csv"
    with table.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frame", "speed", "yawRate"])
        writer.writerows([i, s, y] for i, (s, y) in enumerate(rows))
    assert np.allclose(read_odometry(folder), rows) and np.allclose(read_odometry(table), rows)
    a = stream_actions(read_odometry(table), 4, 3, dt=0.2)  # steps after frame 4: rows 4, 5, then 5 held
    assert a.shape == (3, 2) and torch.allclose(a, 0.2 * torch.tensor([rows[4], rows[5], rows[5]]), atol=1e-6)
    bad = tmp_path / "bad.csv"
    bad.write_text("speed,yaw\n1,0\n")
    with pytest.raises(OdometryError, match=r"lacks \['yawRate'\]"):
        read_odometry(bad)


# --------------------------------------------------------------------------------------------------------
# the LightningModule, the stream, the planner and df3-predict
# --------------------------------------------------------------------------------------------------------
def conditioned_module(tmp: Path):
    from df3.lit.build import build_module

    cfg = tiny_cfg(tmp, "model=df3_actions", "model.context_attention=frame", "data.actions=true")
    torch.manual_seed(0)
    module = build_module({**cfg, "stage": {**cfg["stage"], "segmenter_cfg": cfg["segmenter"]}})
    with torch.no_grad():  # a trained-looking ego-flow field: the actions must change the forecast
        for p in module.forecaster.trainable_parameters():
            p.add_(0.05 * torch.randn_like(p))
    return module, cfg


def test_the_forecasting_module_threads_actions_and_names_data_actions(tmp_path):
    from df3.lit.build import build_module

    cfg = tiny_cfg(tmp_path, "model=df3_actions")
    with pytest.raises(ValueError, match="model=df3_actions forecasts .*set data.actions=true"):
        build_module(cfg)
    module, _ = conditioned_module(tmp_path)
    nw = 3  # 64x128 frames in three 64x64 windows
    batch = {"frames": torch.randn(2, 4, 3, 64, 128), "target_frames": torch.randn(2, 3, 3, 64, 128)}
    with pytest.raises(ValueError, match="no 'actions': set data.actions=true"):
        module.batch_actions(batch, nw)
    batch["actions"] = torch.rand(2, 6, 2) * 3
    with torch.no_grad():
        context, layout = module.encode_clip(batch, "frames")
        rolled = module.rollout_batch(batch, context, layout.num_windows)  # [B * nw, 3, N, C]
        by_hand = module.forecaster.rollout(context, 3, batch["actions"][:, 3:].repeat_interleave(nw, 0))
        other = module.rollout_batch({**batch, "actions": batch["actions"] * 2}, context, layout.num_windows)
    assert rolled.shape[:2] == (2 * nw, 3) and torch.equal(rolled, by_hand)
    assert not torch.allclose(rolled, other, atol=1e-4)
    assert torch.isfinite(module.training_step(batch, 0))  # loss.supervise follows the config (last)


def test_a_checkpoint_written_before_actions_loads_strictly(tmp_path):
    from df3.lit.build import load_forecasting

    path = tmp_path / "old.ckpt"
    module = save_forecasting_checkpoint(tiny_cfg(tmp_path, "model.context_attention=frame"), path)
    ckpt = torch.load(path, weights_only=True)
    ckpt["hyper_parameters"]["cfg"]["data"].pop("actions")  # the config as df3 stored it before actions
    torch.save(ckpt, path)
    loaded, run_cfg = load_forecasting(path)  # strict: no key missing or unexpected
    assert type(loaded.forecaster) is DF3Forecaster
    ctx = torch.randn(3, 4, module.forecaster.num_tokens, 64)
    with torch.no_grad():
        assert torch.equal(loaded.forecaster.rollout(ctx, 3), module.forecaster.rollout(ctx, 3))


def test_the_stream_imagines_k_candidates_like_k_streams_and_the_planner_scores_them(tmp_path):
    from df3.deploy.stream import StreamingForecaster

    module, _ = conditioned_module(tmp_path)
    planner = CostMapPlanner(grid=(4, 8))
    stream = StreamingForecaster.from_module(module, hooks=[planner])
    frames = moving_shapes(5)
    action = torch.tensor([1.5, 0.0])
    candidates = torch.tensor([[0.0, 0.0], [1.5, 0.0], [4.0, 0.05]])  # stop, as logged, faster and turning
    for f in frames[:3]:
        r = stream.push(f, action, candidates)
        assert not r.ready and r.imagined == {} and "candidates" not in r.hooks["cost_map"]
    r = stream.push(frames[3], action, candidates)
    assert r.ready and set(r.imagined) == {1, 3} and r.imagined[3].shape == (3, *r.forecasts[3].shape)
    assert r.imagined_segmentations[1].shape == (3, 64, 128)
    scored = r.hooks["cost_map"]["candidates"]
    assert scored["costs"][3].shape == (3, 4, 8) and scored["score"].shape == (3,)
    for k in range(3):  # the same as a stream driven by candidate k
        alone = StreamingForecaster.from_module(module)
        for f in frames[:4]:
            single = alone.push(f, candidates[k])
        for h in (1, 3):
            assert torch.allclose(r.imagined[h][k], single.forecasts[h], atol=1e-5)
            assert torch.equal(scored["costs"][h][k], planner.cost_map(single.forecast_segmentations[h]))
    assert torch.allclose(r.imagined[1][1], r.forecasts[1], atol=1e-5)  # candidate 1 is the commanded action
    assert not torch.allclose(r.imagined[3][0], r.imagined[3][2], atol=1e-3)
    assert scored["best"] == int(scored["score"].argmin())
    with pytest.raises(ValueError, match="push\\(frame, action=...\\).*model=df3_actions"):
        stream.push(frames[4])
    with pytest.raises(ValueError, match=r"push\(candidates=...\) of shape \(3, 2, 2\); expected \[K, 3, 2\]"):
        stream.push(frames[4], action, torch.zeros(3, 2, 2))


def test_df3_predict_takes_actions_from_a_csv_or_a_vehicle_folder(tmp_path):
    import cv2

    from df3.cli.predict import predict

    module, cfg = conditioned_module(tmp_path)
    ckpt = tmp_path / "ck" / "forecaster.ckpt"
    save_forecasting_checkpoint(cfg, ckpt)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i, f in enumerate(moving_shapes(6)):
        cv2.imwrite(str(frames / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vehicles = tmp_path / "vehicles"
    vehicles.mkdir()
    table = tmp_path / "odometry.csv"
    with table.open("w", newline="") as f:
        f.write("speed,yawRate\n")
        for i in range(6):
            speed, yaw = odometry_of(i)
            f.write(f"{speed},{yaw}\n")
            (vehicles / f"x_000000_{i:06d}_vehicle.json").write_text(json.dumps({"speed": speed, "yawRate": yaw}))
    base = {"input": str(frames), "checkpoint": str(ckpt), "video": False, "progress": False, "action_dt": 3 / 17,
            "context_step_s": "every_frame"}
    for actions in (table, vehicles):
        report = predict({**base, "output": str(tmp_path / f"out_{actions.name}"), "actions": str(actions)})
        assert report["error"] is None and sum(f["ready"] for f in report["frames"]) == 3
        assert report["actions"] == str(actions) and report["stream"]["action_conditioned"]
    with pytest.raises(ValueError, match="action-conditioned .*give actions="):
        predict({**base, "output": str(tmp_path / "none")})
    short = tmp_path / "short.csv"
    short.write_text("speed,yawRate\n1,0\n")
    with pytest.raises(OdometryError, match="holds 1 row.*has 6 frame"):
        predict({**base, "output": str(tmp_path / "short"), "actions": str(short)})
    report = predict({**base, "output": str(tmp_path / "nodt"), "actions": str(table), "action_dt": None})
    assert report["action_dt"] == pytest.approx(1 / 17)  # every frame of a folder at input_fps 17 (the default)


# --------------------------------------------------------------------------------------------------------
# end to end: df3-train with actions, and the measurement
# --------------------------------------------------------------------------------------------------------
def test_training_reads_actions_into_the_conditioned_checkpoint(tmp_path):
    from df3.cli.runner import train
    from test_pipeline import TINY, compose_train

    # in this process: the console scripts are tested in test_pipeline
    train(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp_path / 'data'}", "trainer.max_steps=2",
                         "model=df3_actions", "data.actions=true", "data.val_sets=[eval_short]",
                         f"paths.output_dir={tmp_path / 'run'}"]))
    summary = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert summary["global_step"] == 2 and 0 < summary["metrics"]["val/short/df3/feature_cos"] <= 1
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    sd = torch.load(ckpt, weights_only=True)["state_dict"]
    assert "forecaster.ego_flow.field" in sd
    # a conditioned model without data.actions=true is refused by name: test_the_forecasting_module_threads_actions...


def test_the_measurement_runs_on_a_tiny_world(tmp_path):
    """df3.actions.measure on untrained modules: the tables' rows, the comparisons and the candidate GFLOPs exist
    (the numbers of docs/actions.md come from python -m df3.cli.actions on the embedded default)."""
    from df3.actions.measure import LOGGED, format_measurement, measure, write_measurement
    from df3.lit.build import build_module
    from df3.utils.cfg import plain
    from test_pipeline import TINY, compose_train

    modules = {}
    for name, model in (("off", "df3"), ("flow", "df3_actions")):
        cfg = plain(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp_path / 'data'}",
                                   f"paths.output_dir={tmp_path / 'run'}", "data.actions=true",
                                   f"model={model}", "model.context_attention=frame"]))
        torch.manual_seed(0)
        modules[name] = build_module({**cfg, "stage": {**cfg["stage"], "segmenter_cfg": cfg["segmenter"]}})
    modules["flow"].segmenter.load_state_dict(modules["off"].segmenter.state_dict())  # one read-out
    data = modules["off"].run_config["data"]
    S.generate(data["synthetic"], data["root"])
    S.write_counterfactuals(data["synthetic"], data["root"], horizons=("short",), alternatives=("logged", "stop"))
    result = measure(modules, "off", ("short",), ("stop",), draws=20)
    rows = [r["method"] for r in result["logged"]["short"]["rows"]]
    assert rows == ["oracle", "copy_last", "warp_ego", "off", "flow"]
    stop = result["counterfactual"]["short"]["stop"]
    assert [r["method"] for r in stop["rows"]][-1] == "flow" + LOGGED
    assert {(d["a"], d["b"]) for d in stop["differences"]} == {("flow", "off"), ("flow", "warp_ego"),
                                                               ("flow", "flow" + LOGGED)}
    flops = result["flops"]["flow"]  # df3.bench.measures.candidate_flops, on meta copies: the modules stay put
    assert 0 < flops["t+1"]["extra_candidate"] < flops["t+1"]["full_forecast"]
    assert next(modules["flow"].forecaster.parameters()).device.type == "cpu"
    out = write_measurement(result, tmp_path / "m")
    assert "counterfactual drive `stop`" in (out / "actions.md").read_text() == format_measurement(result) + "\n"
    assert json.loads((out / "actions.json").read_text())["logged"]["short"]["samples"] == 2


def test_df3_actions_draws_the_forecasts_under_each_drive(tmp_path):
    """The command's path on an untrained tiny model (actions.reuse=true: its checkpoint, no training): the
    counterfactual set, the tables, and actions_candidates_<run>.png, one row per drive."""
    import cv2
    from hydra import compose, initialize_config_dir

    from df3.cli.actions import run_actions
    from df3.config import conf_dir
    from df3.utils.cfg import plain
    from df3.viz import PANEL_PX, TITLE_PX
    from test_pipeline import TINY, compose_train

    out = tmp_path / "actions"
    cfg = plain(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp_path / 'data'}",
                               f"paths.output_dir={tmp_path / 'run'}", "data.actions=true", "model=df3_actions",
                               "model.context_attention=frame", "data.synthetic.num_sequences.train=1"]))
    save_forecasting_checkpoint(cfg, out / "checkpoints" / "forecaster_flow.ckpt")
    S.generate(cfg["data"]["synthetic"], cfg["data"]["root"])
    with initialize_config_dir(conf_dir(), version_base="1.3"):
        actions = compose("actions", overrides=[f"actions.output_dir={out}", "actions.reuse=true",
                                                "actions.runs=[flow]", "actions.horizons=[mid]",
                                                "actions.alternatives=[stop]", "actions.bootstrap_draws=20",
                                                "actions.figure_snippet=1", f"paths.data_dir={tmp_path / 'data'}"])
    result = run_actions(actions)
    figure = out / "actions_candidates_flow.png"
    assert result["figures"] == [str(figure)] and result["flops"]["flow"]["t+3"]["extra_candidate"] > 0
    assert [r["method"] for r in result["counterfactual"]["mid"]["stop"]["rows"]][-1] == "flow" + "@logged"
    H, W = cfg["data"]["image_size"]
    # rows: logged, stop; columns: context, rendered t+1, forecast t+1, rendered t+3, true t+3, forecast t+3
    assert cv2.imread(str(figure)).shape == (2 * round(PANEL_PX * H / W) + TITLE_PX, 6 * PANEL_PX, 3)
    assert json.loads((out / "actions.json").read_text())["figures"] == [str(figure)]
