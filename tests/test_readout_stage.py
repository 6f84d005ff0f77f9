"""stage=readout: depth and normal heads trained through df3-train on a small world's labelled frames, exported as a
read-out checkpoint that holds the heads (no backbone) and its card, with the validation metrics logged."""

from __future__ import annotations

import json

import pytest
import torch
from hydra import compose, initialize_config_dir

from df3.cli.runner import train
from df3.config import CONF_DIR
from df3.lit.common import is_backbone_key
from test_pipeline import TINY, compose_train


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("readout")


@pytest.fixture(scope="module")
def exported(tmp):
    """A read-out trained 3 steps through df3-train, exported (stage.export)."""
    export = tmp / "readout.ckpt"
    cfg = compose_train(["stage=readout", *TINY, f"paths.data_dir={tmp / 'data'}", f"paths.output_dir={tmp / 'run'}",
                         "trainer.max_steps=3", "schedule.readout.epochs=2", f"stage.export={export}"])
    assert list(cfg.data.targets) == ["depth", "normals"]  # the stage loads what its read-out reads
    return export, train(cfg)


def test_one_readout_run_through_df3_train(exported):
    export, summary = exported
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


def test_stage2_reads_the_forecast_out_as_depth_and_normals(tmp, exported):
    """stage.readout_ckpt: oracle, copy-last and DF³ rows get the depth and normal metrics at t+1 and t+3, DF³ −
    copy-last its paired bootstrap interval per metric, and results.md the columns in DINO-Foresight's order."""
    export, _ = exported
    cfg = compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp / 'data'}",
                         f"paths.output_dir={tmp / 'stage2'}", "trainer.max_steps=2", "schedule.forecasting.epochs=1",
                         f"stage.readout_ckpt={export}", "data.targets=[depth,normals]"])
    summary = train(cfg)
    rows = {(r["method"], r["horizon"]): r for r in summary["rows"]}
    assert set(rows) == {(m, h) for m in ("oracle", "copy_last", "df3") for h in ("short", "mid")}
    # the read-out changes nothing of stage 2: the same forecaster trained, the same segmentation rows
    bare = train(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp / 'data'}",
                                f"paths.output_dir={tmp / 'stage2_bare'}", "trainer.max_steps=2",
                                "schedule.forecasting.epochs=1"]))
    with_readout = summary["module"].forecaster.state_dict()
    assert all(torch.equal(v, with_readout[k]) for k, v in bare["module"].forecaster.state_dict().items())
    assert [(r["method"], r["horizon"], r.get("feature_cos")) for r in bare["rows"]] == [
        (r["method"], r["horizon"], r.get("feature_cos")) for r in summary["rows"]]
    for r in rows.values():
        assert 0 < r["depth_abs_rel"] < 10 and 0 <= r["depth_delta1"] <= 100 and 0 <= r["normals_mean_angle"] <= 180
    module = summary["module"]
    assert {(d["horizon"], d["task"]) for d in module.dense_differences} == {
        (h, t) for h in ("short", "mid") for t in ("depth", "normals")}
    d = next(d for d in module.dense_differences if d["task"] == "depth" and d["horizon"] == "short")
    expected = rows["df3", "short"]["depth_abs_rel"] - rows["copy_last", "short"]["depth_abs_rel"]
    assert d["abs_rel"]["value"] == pytest.approx(expected, abs=1e-5) and d["abs_rel"]["low"] <= d["abs_rel"]["high"]
    md = (tmp / "stage2" / "results.md").read_text()
    assert "| method | horizon | mIoU | MO-mIoU | δ1 | AbsRel | normals m (°) | normals 11.25° | feature cos |" in md
    assert "## Depth and normals" in md and "DF³ − Copy-last, depth at short (t+1): abs_rel" in md
    # a read-out of tasks the data does not load is named
    no_targets = compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp / 'data'}",
                                f"paths.output_dir={tmp / 'stage2b'}", "trainer.max_steps=2",
                                "schedule.forecasting.epochs=1", f"stage.readout_ckpt={export}"])
    with pytest.raises(ValueError, match=r"set data.targets=\['depth', 'normals'\]"):
        train(no_targets)
    # a segmentation checkpoint is not a read-out checkpoint
    with pytest.raises(ValueError, match="expected a df3 stage=readout checkpoint"):
        stage2 = tmp / "stage2" / "checkpoints" / "last.ckpt"
        train(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp / 'data'}",
                             f"paths.output_dir={tmp / 'stage2c'}", f"stage.readout_ckpt={stage2}"]))


def test_df3_eval_reads_any_forecaster_out_with_a_readout_checkpoint(tmp, exported):
    """df3-eval readout_ckpt=<file>: a forecaster trained without a read-out gets depth and normal rows, as stage 2
    gives them, with data.targets set from the read-out's tasks."""
    from df3.cli.runner import evaluate
    from df3.utils.cfg import plain
    from test_stream import save_forecasting_checkpoint

    export, _ = exported
    cfg = plain(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={tmp / 'data'}",
                               f"paths.output_dir={tmp / 'bare'}"]))
    save_forecasting_checkpoint(cfg, tmp / "bare" / "forecaster.ckpt")
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        eval_cfg = plain(compose("eval", overrides=[f"checkpoint={tmp / 'bare' / 'forecaster.ckpt'}",
                                                    f"readout_ckpt={export}", f"paths.output_dir={tmp / 'ev'}",
                                                    f"paths.data_dir={tmp / 'data'}", "horizon=short"]))
    result = evaluate(eval_cfg)
    assert all(r["depth_abs_rel"] > 0 and 0 <= r["normals_mean_angle"] <= 180 for r in result["rows"])
    dense = json.loads((tmp / "ev" / "results.json").read_text())["dense"]
    assert {(d["task"], d["horizon"]) for d in dense} == {("depth", "short"), ("normals", "short")}
