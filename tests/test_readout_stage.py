"""stage=readout: depth and normal heads trained through df3-train on a small world's labelled frames, exported as a
read-out checkpoint that holds the heads (no backbone) and its card, with the validation metrics logged."""

from __future__ import annotations

import json

import torch

from df3.cli.runner import train
from df3.lit.common import is_backbone_key
from test_pipeline import TINY, compose_train


def test_one_readout_run_through_df3_train(tmp_path):
    export = tmp_path / "readout.ckpt"
    cfg = compose_train(["stage=readout", *TINY, f"paths.data_dir={tmp_path / 'data'}",
                         f"paths.output_dir={tmp_path / 'run'}", "trainer.max_steps=3", "schedule.readout.epochs=2",
                         f"stage.export={export}"])
    assert list(cfg.data.targets) == ["depth", "normals"]  # the stage loads what its read-out reads
    summary = train(cfg)
    assert summary["global_step"] == 3
    m = summary["metrics"]
    assert 0 < m["val/depth_abs_rel"] < 10 and 0 <= m["val/depth_delta1"] <= 100
    assert 0 <= m["val/normals_mean_angle"] <= 180 and 0 <= m["val/normals_within_11_25"] <= 100
    state = torch.load(export, weights_only=True)["state_dict"]
    assert sorted(state) == ["readout.heads.depth.bias", "readout.heads.depth.weight", "readout.heads.normals.bias",
                             "readout.heads.normals.weight"]
    assert not any(is_backbone_key(k) for k in state)
    card = json.loads(export.with_suffix(".json").read_text())
    assert card["tasks"] == ["depth", "normals"] and card["steps"] == 3
