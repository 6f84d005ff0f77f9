"""df3-eval on a set without labels (data.source=video): the feature-level rows at t+1 and t+3, cosine and the
feature loss's terms of copy-last and DF³ against the true future features, DF³ − copy-last with its paired bootstrap
interval, in results.json / results.md and on stdout.

One tiny stage-2 checkpoint of the synthetic world (its forecaster perturbed off its init, a stage-1 segmenter
inside) is scored on two videos written here: the rows match the cosine and loss recomputed on the same samples by
hand, and the segmenter scores no mIoU on labels that are not there.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from hydra import compose, initialize_config_dir

from df3.cli.runner import evaluate
from df3.config import CONF_DIR
from df3.lit.build import load_forecasting
from df3.lit.common import build_datamodule
from df3.utils.cfg import plain
from test_data_video import write_video
from test_init_from import perturbed_stage2

STEPS = {"short": 1, "mid": 3}
TERMS = ("loss", "cos", "huber", "nce")  # what df3.losses.FeatureLoss returns


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("eval_labelless")


@pytest.fixture(scope="module")
def checkpoint(tmp) -> Path:
    """A stage-2 checkpoint of the synthetic world at a 64x64 window, with a stage-1 segmenter."""
    return perturbed_stage2(tmp)


@pytest.fixture(scope="module")
def videos(tmp) -> Path:
    root = tmp / "videos"
    for i in range(2):
        write_video(root / f"cam{i}.mp4", 150)  # 5 s at 30 fps: a few eval segments each
    return root


def data_of(videos: Path) -> dict:
    """Every video scored (val_fraction 1), all samples of a horizon in one batch."""
    return {"source": "video", "root": str(videos), "val_fraction": 1.0, "val_batch_size": 16, "num_workers": 0}


def data_overrides(videos: Path) -> list[str]:
    return [f"data.{k}={v}" for k, v in data_of(videos).items()]


@pytest.fixture(scope="module")
def evaluated(tmp, checkpoint, videos):
    """df3-eval's run (conf/eval.yaml composed as the console script composes it), its stdout captured."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("eval", overrides=[f"checkpoint={checkpoint}", *data_overrides(videos),
                                         f"output_dir={tmp / 'ev'}", f"paths.output_dir={tmp / 'ev_run'}",
                                         "trainer.enable_progress_bar=false"])
    return evaluate(plain(cfg))


def by_row(features: dict) -> dict:
    return {(r["method"], r["horizon"]): r for r in features["rows"]}


def test_the_rows_are_feature_level_at_both_horizons(evaluated, tmp):
    rows = by_row(evaluated["features"])
    assert set(rows) == {(m, h) for m in ("copy_last", "df3") for h in STEPS}
    for (_, h), r in rows.items():
        assert r["steps"] == STEPS[h] and r["samples"] >= 4
        assert -1 <= r["feature_cos"] <= 1
        assert tuple(r["loss"]) == TERMS and all(torch.isfinite(torch.tensor(v)) for v in r["loss"].values())
    # no labels: the segmenter in the file scores no mIoU, and the paper rows keep their feature cosine
    assert all("miou" not in r for r in evaluated["rows"])
    paper = {(r["method"], r["horizon"]): r for r in evaluated["rows"]}
    for key, r in rows.items():
        assert r["feature_cos"] == pytest.approx(paper[key]["feature_cos"], abs=1e-6)
    results = json.loads((tmp / "ev" / "results.json").read_text())
    assert results["features"] == json.loads(json.dumps(evaluated["features"]))
    assert results["config"]["data"]["source"] == "video"


def test_the_bootstrap_interval_holds_the_difference_of_the_rows(evaluated):
    rows = by_row(evaluated["features"])
    diffs = {d["horizon"]: d for d in evaluated["features"]["differences"]}
    assert set(diffs) == set(STEPS)
    for h, d in diffs.items():
        assert (d["method"], d["baseline"], d["samples"]) == ("df3", "copy_last", rows[("df3", h)]["samples"])
        pairs = [(d["feature_cos"], rows[("df3", h)]["feature_cos"] - rows[("copy_last", h)]["feature_cos"])]
        pairs += [(d["loss"][k], rows[("df3", h)]["loss"][k] - rows[("copy_last", h)]["loss"][k]) for k in TERMS]
        for b, value in pairs:
            assert b["value"] == pytest.approx(value, abs=1e-6)
            assert b["low"] <= b["value"] <= b["high"] and b["draws"] == 1000 and b["level"] == 0.95


def test_cosine_and_loss_match_a_computation_by_hand(evaluated, checkpoint, videos, tmp):
    """The same checkpoint and samples, encoded and rolled out here (one batch holds every sample)."""
    module, run_cfg = load_forecasting(checkpoint, data_of(videos), "both", data_dir=tmp / "data")
    module.eval()
    dm = build_datamodule(run_cfg, module.backbone)
    dm.prepare_data()
    rows = by_row(evaluated["features"])
    P = module.backbone.num_prefix_tokens
    for h, loader in zip(("short", "mid"), dm.val_dataloader()):
        batches = list(loader)
        assert len(batches) == 1 and not batches[0]["has_label"].any()
        batch = batches[0]
        with torch.no_grad():
            context = module.backbone.encode_context(batch["frames"])  # [B, T, N, C]: the image is the one window
            target = module.backbone.encode_context(batch["target_frames"][:, -1:])[:, 0]
            forecast = module.forecaster.rollout(context, STEPS[h])[:, -1]
            for method, pred in (("copy_last", context[:, -1]), ("df3", forecast)):
                row = rows[(method, h)]
                assert row["samples"] == batch["frames"].shape[0]
                cos = F.cosine_similarity(pred[:, P:], target[:, P:], dim=-1).mean()
                assert row["feature_cos"] == pytest.approx(float(cos), abs=1e-5)
                loss = module.loss(pred, target)  # the batch's mean: every sample weighs the same
                assert row["loss"] == pytest.approx({k: float(loss[k]) for k in TERMS}, rel=1e-4, abs=1e-6)


def test_results_md_carries_the_feature_section(evaluated, tmp):
    md = (tmp / "ev" / "results.md").read_text()
    assert "## Feature level" in md and "| mIoU |" not in md and "No mIoU (no labelled sample" in md
    assert "| DF³ | mid (t+3) |" in md and "| Copy-last | short (t+1) |" in md
    for h, n in STEPS.items():
        assert f"DF³ − Copy-last at {h} (t+{n}): feature cos " in md


def test_df3_eval_prints_the_rows(tmp, checkpoint, videos, capsys):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("eval", overrides=[f"checkpoint={checkpoint}", *data_overrides(videos), "horizon=short",
                                         f"output_dir={tmp / 'ev_short'}", f"paths.output_dir={tmp / 'ev_run'}",
                                         "trainer.enable_progress_bar=false"])
    evaluate(plain(cfg))
    out = capsys.readouterr().out
    assert "## Feature level" in out and "| mIoU |" not in out and "mid (t+3)" not in out
    assert "DF³ − Copy-last at short (t+1): feature cos " in out


def test_another_source_needs_a_root(checkpoint):
    with pytest.raises(ValueError, match=r"data.source='video'.*give data.root"):
        load_forecasting(checkpoint, {"source": "video"})


def test_a_forecaster_of_videos_is_scored_on_a_labelled_world(tmp, checkpoint, videos):
    """A stage-2 run of data=video (its stored config names the videos), scored with labels on the synthetic world
    at data.root: the world's config is read from that root's marker, and a root without one is refused."""
    from df3.data.errors import DatasetError
    from df3.data.synthetic import SyntheticCityConfig, generate

    ckpt = torch.load(checkpoint, weights_only=False)
    cfg = ckpt["hyper_parameters"]["cfg"]
    world = SyntheticCityConfig.from_dict({**cfg["data"]["synthetic"], "seed": 5})  # not the one stored
    root = generate(world, tmp / "labelled_world")
    cfg["data"] = {**cfg["data"], **data_of(videos), "synthetic": None}  # as a data=video run stores it
    torch.save(ckpt, tmp / "video_run.ckpt")
    module, run_cfg = load_forecasting(tmp / "video_run.ckpt", {"source": "synthetic", "root": str(root)})
    assert run_cfg["data"]["synthetic"] == world.to_dict() and run_cfg["data"]["root"] == str(root)
    dm = build_datamodule(run_cfg, module.backbone)
    dm.prepare_data()  # the world is there: nothing is written
    dm.setup("validate")
    assert len(dm.val_dataloader()[0].dataset) == world.num_sequences["val"]
    with pytest.raises(DatasetError, match="holds no synthetic world"):
        load_forecasting(tmp / "video_run.ckpt", {"source": "synthetic", "root": str(videos)})
