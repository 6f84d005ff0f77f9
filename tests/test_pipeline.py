"""Training and evaluation through the real entry points: Hydra composition, Lightning runs, sweeps, resume,
determinism, DDP on CPU, the NaN guard, and the tiny demo preset."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from df3.cli.runner import build_datamodule, evaluate, train
from df3.config import CONF_DIR
from df3.lit.build import load_forecasting
from df3.utils.cfg import plain

BIN = Path(sys.executable).parent

# A tiny world and a tiny random-init DINOv3-architecture backbone: plumbing, not learning.
TINY = [
    "backbone=tiny", "backbone.checkpoint=null", "backbone.context_layer=2", "backbone.model_kwargs.patch_size=16",
    "backbone.model_kwargs.embed_dim=64", "backbone.model_kwargs.depth=3", "backbone.model_kwargs.num_heads=2",
    "data.image_size=[64,128]",  # the world writes its frames at data.image_size
    "data.synthetic.num_sequences.train=4", "data.synthetic.num_sequences.val=2", "data.synthetic.num_objects=[2,3]",
    "data.batch_size=2", "data.num_workers=0", "segmenter.num_queries=8", "segmenter.loss.num_points=256",
    "callbacks.progress_bar=null", "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def run_cli(name: str, *args: str, cwd: Path, env_extra: dict | None = None, check: bool = True):
    env = {**os.environ, "PYTHONHASHSEED": "0", **(env_extra or {})}
    proc = subprocess.run([str(BIN / name), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"{name} {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n"
                             f"{proc.stderr[-6000:]}")
    return proc


def compose_train(overrides: list[str]):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides)


def save_module(module, path: Path) -> Path:
    """``module`` as a Lightning checkpoint at ``path``, as a Trainer writes one, without training it."""
    import lightning as L

    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", devices=1)
    trainer.strategy.connect(module)
    path.parent.mkdir(parents=True, exist_ok=True)
    trainer.save_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory, data_dir):
    """A stage-1 run through the df3-train console script; its checkpoint feeds stage 2."""
    cwd = tmp_path_factory.mktemp("seg")
    run_cli("df3-train", "stage=segmentation", *TINY, f"paths.data_dir={data_dir}", "trainer.max_steps=3",
            "hydra.run.dir=run", "stage.export=run/stage1.ckpt", cwd=cwd)
    ckpt = cwd / "run" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    exported = torch.load(cwd / "run" / "stage1.ckpt", weights_only=True)["state_dict"]  # stage.export: the slim file
    assert exported and all(k.startswith("segmenter.") and ".backbone." not in k for k in exported)
    assert json.loads((cwd / "run" / "stage1.json").read_text())["steps"] == 3
    summary = json.loads((cwd / "run" / "metrics.json").read_text())
    assert summary["global_step"] == 3 and 0 <= summary["metrics"]["val/miou"] <= 100
    sd = torch.load(ckpt, weights_only=True)["state_dict"]
    assert sd and not any(k.startswith("backbone.") or ".backbone." in k for k in sd)  # the frozen ViT is not saved
    return ckpt


def test_every_experiment_composes():
    for path in sorted((CONF_DIR / "experiment").glob("*.yaml")):
        pinned = {"ablation_fusion": "forecasting", "ablation_radius": "forecasting", "pretrain_family": "pretrain",
                  "segmenter_family": "segmentation"}
        cfg = compose_train([f"experiment={path.stem}", "paths.output_dir=/tmp/x"])
        if path.stem in pinned:
            assert cfg.stage.name == pinned[path.stem], path.name
        for stage in ("segmentation", "forecasting"):
            cfg = compose_train([f"experiment={path.stem}", f"stage={stage}", "paths.output_dir=/tmp/x"])
            resolved = OmegaConf.to_container(cfg, resolve=True)
            assert resolved["backbone"]["_target_"] == "df3.backbone.FrozenViT", path.name
            assert resolved["trainer"]["max_epochs"] >= 1
    paper = compose_train(["experiment=paper_table1", "stage=forecasting", "paths.output_dir=/tmp/x"])
    assert paper.backbone.name == "vit_base_patch16_dinov3" and list(paper.data.image_size) == [768, 1536]
    assert list(paper.window.size) == [768, 768] and paper.trainer.max_epochs == 400
    assert paper.stage.module.optimizer.lr == 5e-5 and list(paper.fusion.radii) == [1, 2, 4, 8]
    for name in ("paper_table1", "ablation_fusion", "ablation_radius"):  # Eq. 8: every context step, native labels
        cfg = compose_train([f"experiment={name}", "stage=forecasting", "paths.output_dir=/tmp/x"])
        assert cfg.loss.supervise == "all" and cfg.data.num_targets == 1 and cfg.data.score_at == "native", name
    rows = compose_train(["experiment=ablation_fusion", "fusion=concat", "fusion.shortcut=false", "loss.lambda_nce=0",
                          "paths.output_dir=/tmp/x"])  # Table II's other readings are plain overrides of the sweep
    assert rows.fusion.shortcut is False and rows.loss.lambda_nce == 0


def test_forecasting_train_then_eval_cli(tmp_path, data_dir, seg_ckpt):
    run_cli("df3-train", "stage=forecasting", *TINY, f"paths.data_dir={data_dir}", "trainer.max_steps=3",
            f"stage.segmenter_ckpt={seg_ckpt}", "hydra.run.dir=run", cwd=tmp_path)
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    methods = {(r["method"], r["horizon"]) for r in results["rows"]}
    assert methods == {(m, h) for m in ("oracle", "copy_last", "df3") for h in ("short", "mid")}
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):  # in this process (df3-eval, the console
        evaluate(plain(compose("eval", overrides=[f"checkpoint={ckpt}", "horizon=mid",  # script: the DDP test)
                                                  f"output_dir={tmp_path / 'ev'}", "paths.output_dir=."])))
    ev = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert {r["horizon"] for r in ev["rows"]} == {"mid"}
    for r in ev["rows"]:
        assert 0 <= r["miou"] <= 100 and 0 <= r["mo_miou"] <= 100
    assert "| method |" in (tmp_path / "ev" / "results.md").read_text()
    # the eval of the same checkpoint reproduces the training run's last validation rows
    by = {(r["method"], r["horizon"]): r for r in results["rows"]}
    for r in ev["rows"]:
        assert r["miou"] == pytest.approx(by[(r["method"], "mid")]["miou"], abs=1e-4)
    # the same weights on the frame-causal context a loss.supervise=all model trains on: only DF³'s row moves
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        causal = evaluate(plain(compose("eval", overrides=[f"checkpoint={ckpt}", "horizon=mid",
                                                           "model.context_attention=causal",
                                                           f"output_dir={tmp_path / 'ev_causal'}",
                                                           "paths.output_dir=."])))
        with pytest.raises(ValueError, match="model.num_context: an evaluation may change only"):
            evaluate(plain(compose("eval", overrides=[f"checkpoint={ckpt}", "+model.num_context=3",
                                                      f"output_dir={tmp_path / 'bad'}", "paths.output_dir=."])))
    rows = {r["method"]: r for r in ev["rows"]}
    for r in causal["rows"]:
        if r["method"] != "df3":
            assert r["miou"] == pytest.approx(rows[r["method"]]["miou"], abs=1e-4)
    assert json.loads((tmp_path / "ev_causal" / "results.json").read_text())["config"]["model"][
        "context_attention"] == "causal"
    module, _ = load_forecasting(ckpt, model_overrides={"context_attention": "causal"})
    assert module.forecaster.context_attention == "causal"


def test_multirun_sweep_and_report(tmp_path, data_dir, seg_ckpt):
    """One sweep of four jobs whose first two fail (T=1 context frame): the sweep keeps going, the report
    lists the two fusion rows and the failures."""
    run_cli("df3-train", "-m", "stage=forecasting", *TINY, f"paths.data_dir={data_dir}", "trainer.max_steps=2",
            f"stage.segmenter_ckpt={seg_ckpt}", "data.val_sets=[eval_short]", "model.num_context=1,4",
            "fusion=concat,warp_xcorr", "hydra.sweep.dir=sweep", cwd=tmp_path)
    for failed in ("0", "1"):
        assert "num_context" in (tmp_path / "sweep" / failed / "error.txt").read_text()
    assert (tmp_path / "sweep" / "2" / "results.json").is_file()  # the jobs after the failures still ran
    out = run_cli("df3-report", str(tmp_path), cwd=tmp_path).stdout
    assert "table2_fusion" in out and "| concat |" in out and "| warp_xcorr |" in out
    assert "failed jobs" in out
    assert (tmp_path / "table2_fusion.csv").read_text().count("\n") == 3  # header + 2 fusion modes


def test_submitit_local_sweep_and_report(tmp_path, data_dir, seg_ckpt):
    """The ablation grid through Hydra's submitit launcher (real submitit, local processes): two jobs, one report."""
    run_cli("df3-train", "-m", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=20", "stage=forecasting",
            *TINY, f"paths.data_dir={data_dir}", "trainer.max_steps=2", f"stage.segmenter_ckpt={seg_ckpt}",
            "data.val_sets=[eval_short]", "fusion=concat,warp_xcorr", "hydra.sweep.dir=sweep", cwd=tmp_path)
    sweep = tmp_path / "sweep"
    assert sorted(p.parent.name for p in sweep.glob("*/results.json")) == ["0", "1"]
    assert len(list((sweep / ".submitit").glob("*/*_result.pkl"))) == 2  # each job ran as a submitit job
    out = run_cli("df3-report", str(sweep), cwd=tmp_path).stdout
    assert "table2_fusion" in out and "| concat |" in out and "| warp_xcorr |" in out
    assert "failed jobs" not in out


def _train_inproc(tmp: Path, data_dir: Path, extra: list[str]):

    cfg = compose_train(["stage=segmentation", *TINY, f"paths.data_dir={data_dir}", f"paths.output_dir={tmp}",
                         "logger=csv", *extra])
    return train(cfg)


def test_resume_continues_from_saved_step(tmp_path, data_dir):
    first = _train_inproc(tmp_path / "a", data_dir, ["trainer.max_steps=2"])
    assert first["global_step"] == 2
    resumed = _train_inproc(tmp_path / "b", data_dir, ["trainer.max_steps=4", f"ckpt_path={first['checkpoint']}"])
    assert resumed["global_step"] == 4
    with open(tmp_path / "b" / "csv" / "metrics.csv") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps and min(steps) >= 2 and max(steps) == 4  # the resumed run logged only steps after the saved one


def test_same_seed_same_metrics(tmp_path, data_dir):
    a = _train_inproc(tmp_path / "a", data_dir, ["trainer.max_steps=3"])["metrics"]
    b = _train_inproc(tmp_path / "b", data_dir, ["trainer.max_steps=3"])["metrics"]
    assert a["val/miou"] == b["val/miou"] and a["train/loss"] == b["train/loss"]


def test_rollout_and_task_distillation_training_and_their_key_checks(tmp_path, data_dir, seg_ckpt, monkeypatch):
    from df3.forecaster import DF3Forecaster

    calls, original = [], DF3Forecaster.rollout
    monkeypatch.setattr(DF3Forecaster, "rollout",
                        lambda self, context, steps, **kw: calls.append((self.training, steps))
                        or original(self, context, steps, **kw))
    cfg = compose_train(["stage=forecasting", *TINY, f"paths.data_dir={data_dir}", f"paths.output_dir={tmp_path}",
                         f"stage.segmenter_ckpt={seg_ckpt}", "loss.supervise=rollout", "data.num_targets=3",
                         "loss.lambda_task=0.5",
                         "data.train_strides=[2,3]", "trainer.max_steps=2", "data.val_sets=[eval_mid]",
                         "stage.monitor=val/mid/df3/feature_cos"])
    out = train(cfg)
    assert out["global_step"] == 2 and [c for c in calls if c[0]] == [(True, 3), (True, 3)]  # two training steps
    dm = build_datamodule(OmegaConf.to_container(cfg, resolve=True), out["module"].backbone)
    dm.setup("fit")
    assert next(iter(dm.train_dataloader()))["target_frames"].shape[1] == 3
    logged = (tmp_path / "csv" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "train/task" in logged
    bad = ["stage=forecasting", *TINY, f"paths.data_dir={data_dir}", f"paths.output_dir={tmp_path / 'bad'}"]
    with pytest.raises(ValueError, match="loss.supervise='rollout' with data.num_targets=1"):
        train(compose_train([*bad, "loss.supervise=rollout"]))
    with pytest.raises(ValueError, match="loss.lambda_task=0.5 reads .* set stage.segmenter_ckpt"):
        train(compose_train([*bad, "loss.lambda_task=0.5"]))


def test_nan_loss_stops_with_step_and_keeps_last_good_checkpoint(tmp_path, data_dir):
    import lightning as L

    from df3.lit.build import build_module

    cfg = compose_train(["stage=segmentation", *TINY, f"paths.data_dir={data_dir}", f"paths.output_dir={tmp_path}"])
    module = build_module(OmegaConf.to_container(cfg, resolve=True))
    dm = build_datamodule(OmegaConf.to_container(cfg, resolve=True), module.backbone)
    original = module.training_step

    def poisoned(batch, batch_idx):
        if module.global_step == 2:
            batch = {**batch, "frames": batch["frames"] * float("nan")}
        return original(batch, batch_idx)

    module.training_step = poisoned
    ckpt_cb = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ck", save_last=True, every_n_train_steps=1)
    trainer = L.Trainer(max_steps=10, logger=False, callbacks=[ckpt_cb], enable_progress_bar=False,
                        num_sanity_val_steps=0, limit_val_batches=0)
    with pytest.raises(FloatingPointError, match="global step 2"):
        trainer.fit(module, datamodule=dm)
    last = torch.load(tmp_path / "ck" / "last.ckpt", weights_only=True)
    assert last["global_step"] == 2
    assert all(torch.isfinite(v).all() for v in last["state_dict"].values() if v.is_floating_point())


def test_ddp_on_two_cpu_processes_matches_single_process(tmp_path, data_dir, seg_ckpt):
    """Eval of one checkpoint with one and with two gloo processes gives the same rows (torchmetrics syncs its
    states). Training under DDP is test_cluster's fast_dev_run of trainer=ddp; the checkpoint here is trained in
    this process, which saves one two-process launch."""
    out = train(compose_train(["stage=forecasting", *TINY, f"paths.data_dir={data_dir}", "trainer.max_steps=1",
                               f"stage.segmenter_ckpt={seg_ckpt}", "data.val_sets=[eval_short]",
                               f"paths.output_dir={tmp_path / 'fit'}"]))
    ckpt = Path(out["checkpoint"])
    assert ckpt.is_file()
    # val has 2 sequences; batch 1 per process makes the two halves exact (no padded duplicates)
    common = [f"checkpoint={ckpt}", "horizon=short", "data.val_batch_size=1"]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):  # one process in this one (the console
        evaluate(plain(compose("eval", overrides=[*common, f"output_dir={tmp_path / 'single'}",  # script: above)
                                                  "paths.output_dir=."])))
    run_cli("df3-eval", *common, "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "output_dir=double",
            "hydra.run.dir=e2", cwd=tmp_path)
    one = json.loads((tmp_path / "single" / "results.json").read_text())["rows"]
    two = json.loads((tmp_path / "double" / "results.json").read_text())["rows"]
    for a, b in zip(one, two, strict=True):
        assert a["method"] == b["method"] and a["miou"] == pytest.approx(b["miou"], abs=1e-4)


def test_foresight_baseline_trains_in_the_same_pipeline(tmp_path, data_dir, monkeypatch):
    """stage=foresight_head (PCA + DPT heads for segmentation, depth and normals on annotated frames only, its own
    checkpoint), then stage=foresight (predictor steps against that PCA, the heads frozen) and its rows, with depth
    and normals, in results.json."""
    from df3.lit.foresight import ForesightHeadModule

    seen, original = [], ForesightHeadModule.training_step
    monkeypatch.setattr(ForesightHeadModule, "training_step",
                        lambda self, batch, i: seen.append(batch) or original(self, batch, i))
    baseline = [*TINY, f"paths.data_dir={data_dir}", "backbone.model_kwargs.depth=4", "model.layers=[1,2,3,4]",
                "model.pca_dim=32", "trainer.max_steps=2"]
    step1 = train(compose_train(["model=foresight", "stage=foresight_head", *baseline,
                                 f"paths.output_dir={tmp_path / 'head'}",
                                 "data.label_frames=annotated", "stage.pca_batches=1", "stage.dpt.features=16",
                                 "stage.dpt.out_channels=[8,16,32,32]", "stage.dense_tasks=[depth,normals]"]))
    assert step1["global_step"] == 2 and len(seen) == 2 and bool(step1["module"].pca.fitted)
    assert 0 < step1["metrics"]["val/depth_abs_rel"] and 0 <= step1["metrics"]["val/normals_within_11_25"] <= 100
    for batch in seen:  # the world labels every frame; the head still learns on the annotated (20th) frames only
        assert batch["has_label"].all() and batch["frames"].shape[1] == 1
        assert torch.equal(batch["context_frame_ids"][:, 0], batch["annotated_frame_id"])
    assert 0 <= step1["metrics"]["val/miou"] <= 100
    head_ckpt = Path(step1["checkpoint"])
    assert head_ckpt.is_file()
    state = torch.load(head_ckpt, weights_only=True)["state_dict"]
    assert {k.split(".")[0] for k in state} == {"pca", "head", "dense_heads"}  # no predictor, no backbone

    out = train(compose_train(["model=foresight", "stage=foresight", *baseline, f"paths.output_dir={tmp_path / 'fc'}",
                               f"stage.head_ckpt={head_ckpt}", "model.depth=1", "model.hidden_dim=48",
                               "model.num_heads=2", "data.val_sets=[eval_short]", "data.targets=[depth,normals]"]))
    assert out["global_step"] == 2
    for name, prefix in (("head", "head."), ("dense_heads", "dense_heads.")):  # frozen through the forecasting steps
        part = getattr(out["module"], name).state_dict()
        assert part and all(torch.equal(part[k], state[f"{prefix}{k}"]) for k in part)
    results = json.loads((tmp_path / "fc" / "results.json").read_text())
    rows = results["rows"]
    assert {r["method"] for r in rows} == {"oracle", "copy_last", "foresight"}
    assert all(0 <= r["miou"] <= 100 and r["label_size"] == [64, 128] and r["depth_abs_rel"] > 0
               and 0 <= r["normals_within_11_25"] <= 100 for r in rows)
    assert {(d["method"], d["task"]) for d in results["dense"]} == {("foresight", "depth"), ("foresight", "normals")}


def test_tiny_demo_preset_runs_the_whole_pipeline(tmp_path, data_dir):
    """df3-demo end to end on a much smaller preset: the three stages, the rows (segmentation, depth, normals),
    floors, efficiency and figures."""
    small = [*TINY, "backbone.model_kwargs.depth=4", f"paths.data_dir={data_dir}", "schedule.segmentation.epochs=1",
             "schedule.forecasting.epochs=1", "schedule.readout.epochs=1",
             "schedule.segmentation.val_every=1", "schedule.forecasting.val_every=1", "schedule.readout.val_every=1"]
    # typed as df3-train overrides on df3-demo's own command line: they reach every stage
    out = run_cli("df3-demo", *small, "demo.output_dir=demo", "demo.segmenter_ckpt=null", "demo.readout_ckpt=null",
                  cwd=tmp_path).stdout
    assert "floors:" in out and "Oracle" in out
    demo = tmp_path / "demo"
    results = json.loads((demo / "results.json").read_text())
    assert {(r["method"], r["horizon"]) for r in results["rows"]} == {
        (m, h) for m in ("oracle", "copy_last", "df3") for h in ("short", "mid")}
    # the same forecast read as depth and normals: their columns, DF³ − copy-last with intervals, what they cost
    assert all(0 < r["depth_abs_rel"] and 0 <= r["normals_within_11_25"] <= 100 for r in results["rows"])
    assert {(d["task"], d["horizon"]) for d in results["dense"]} == {(t, h) for t in ("depth", "normals")
                                                                     for h in ("short", "mid")}
    assert "δ1" in out and "AbsRel" in out and "## Depth and normals" in out and results["readout_seconds"] > 0
    assert "depth and normal read-outs:" in out and "read-out trained in this run" in out
    assert set(results["readout_cell_ceilings"]) == {"depth", "normals"} and "per-cell read-out" in out
    assert {c["floor"].split(" ")[0] for c in results["floors"]} == {"finishes", "oracle", "copy-last", "warp_true",
                                                                    "DF³", "depth:"}
    assert len(results["floors"]) == 15 and "torch threads" in out and "loss.supervise=last" in results["extensions"]
    assert results["efficiency"]["df3"]["gflops"] > results["efficiency"]["copy_last"]["gflops"] > 0
    # the headroom rows: f_T warped by the world's true motion, read out by the same segmenter
    assert [c["horizon"] for c in results["warp_ceilings"]] == ["short", "mid"]
    for c in results["warp_ceilings"]:
        ceiling = {r["method"]: r for r in c["rows"]}
        assert set(ceiling) == {"oracle", "copy_last", "warp_ego", "warp_true", "df3"}
        df3 = {r["method"]: r for r in results["rows"] if r["horizon"] == c["horizon"]}["df3"]
        assert abs(ceiling["df3"]["miou"] - df3["miou"]) < 1e-3  # the same samples as the demo's rows
    assert "headroom" in (demo / "results.md").read_text() and "warp_true" in out
    # the second table: the same forecaster on the val split of a world no stage trained on (demo.unseen_seed)
    unseen = results["unseen_world"]
    assert unseen["seed"] == 9 and unseen["root"] != results["config"]["forecasting"]["data"]["root"]
    assert {(r["method"], r["horizon"]) for r in unseen["rows"]} == {
        (m, h) for m in ("oracle", "copy_last", "df3") for h in ("short", "mid")}
    assert unseen["rows"] != results["rows"] and [c["horizon"] for c in unseen["warp_ceilings"]] == ["short", "mid"]
    assert "on a world it never saw: the val split of world 9" in (demo / "results.md").read_text()
    assert {d["task"] for d in unseen["dense"]} == {"depth", "normals"}
    for name in ("segmenter.ckpt", "readout.ckpt", "forecaster.ckpt"):
        assert (demo / "checkpoints" / name).is_file()
    assert sorted(p.name for p in (demo / "figures").glob("*.png")) == ["feature_pca.png", "fig4.png",
                                                                        "multitask.png", "training_curves.png"]
