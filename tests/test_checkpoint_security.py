"""A checkpoint is data, never code (issue 15).

Real tiny checkpoints (real weights) are written once; each crafted copy changes one node that the entry point
would build to a foreign target, a path, or an interpolation. df3-eval, df3-predict, stage 2's
``stage.segmenter_ckpt`` and resuming must refuse it before anything is called, naming the file, the key and the
target, and the victim file must be intact."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from df3.cli.predict import predict
from df3.cli.runner import evaluate, load_forecasting, train
from df3.config import CONF_DIR
from df3.data.datamodule import DF3DataModule
from df3.lit.checkpoint import (
    ALLOWED_MODULES,
    ALLOWED_TARGETS,
    CONFIG_VERSION,
    VERSION_KEY,
    UntrustedConfigError,
)
from df3.utils.cfg import plain
from test_pipeline import TINY, compose_train, save_module

PRECIOUS = "the user's own notes\n"


def compose_cli(name: str, overrides: list[str]) -> dict:
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return plain(compose(name, overrides=overrides))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Genuine checkpoints of both stages (untrained, real weights) and the composed configs of each entry point."""
    from df3.lit.build import build_module

    tmp = tmp_path_factory.mktemp("guard")
    common = [*TINY, f"paths.data_dir={tmp / 'data'}", f"paths.output_dir={tmp / 'train'}"]
    seg_cfg = plain(compose_train(["stage=segmentation", *common]))
    fc_cfg = plain(compose_train(["stage=forecasting", *common]))
    torch.manual_seed(0)
    seg = save_module(build_module(seg_cfg), tmp / "segmenter.ckpt")
    fc_module_cfg = {**fc_cfg, "stage": {**fc_cfg["stage"], "segmenter_cfg": copy.deepcopy(fc_cfg["segmenter"])}}
    fc = save_module(build_module(fc_module_cfg), tmp / "forecaster.ckpt")
    frames = tmp / "frames"
    frames.mkdir()
    for i in range(2):
        cv2.imwrite(str(frames / f"{i:03d}.png"), np.full((64, 128, 3), 40 * i, np.uint8))
    eval_cfg = compose_cli("eval", ["checkpoint=x", "paths.output_dir=x"])
    predict_cfg = compose_cli("predict", [f"input={frames}", "paths.output_dir=x", "progress=false"])
    return {"tmp": tmp, "seg": seg, "fc": fc, "seg_cfg": seg_cfg, "fc_cfg": fc_cfg, "eval": eval_cfg,
            "predict": predict_cfg}


@pytest.fixture
def victim(tmp_path) -> Path:
    path = tmp_path / "victim.txt"
    path.write_text(PRECIOUS)
    return path


def set_key(cfg: dict, key: str, value) -> None:
    *parents, last = key.split(".")
    for k in parents:
        cfg = cfg[k]
    cfg[last] = value


def craft(genuine: Path, out: Path, key: str, value, version: int | None = CONFIG_VERSION) -> Path:
    """A copy of a genuine checkpoint (same weights) whose stored config has ``value`` at ``key``."""
    ckpt = torch.load(genuine, weights_only=True)
    cfg = ckpt["hyper_parameters"]["cfg"]
    set_key(cfg, key, value)
    if version is None:
        ckpt["hyper_parameters"].pop(VERSION_KEY)
    else:
        ckpt["hyper_parameters"][VERSION_KEY] = version
    torch.save(ckpt, out)
    return out


def foreign(kind: str, victim: Path) -> dict:
    """Nodes that, built, destroy ``victim`` or fetch and run code; Hydra's own blocklist lets them through."""
    return {
        "open": {"_target_": "builtins.open", "file": str(victim), "mode": "w"},
        "copy": {"_target_": "shutil.copy", "src": os.devnull, "dst": str(victim)},
        "hub": {"_target_": "torch.hub.load", "repo_or_dir": "someone/repo", "model": "m", "trust_repo": True},
    }[kind]


# (dotted key in the stored config, which foreign node): every node built when a forecasting run is rebuilt
FORECASTING_NODES = [("backbone", "open"), ("model", "copy"), ("loss", "hub"), ("data", "open"),
                     ("fusion.hidden_dim", "copy"),  # fusion is a keyword argument: Hydra builds inside it too
                     ("stage.segmenter_cfg", "open"), ("stage.segmenter_cfg.loss", "copy"),
                     ("stage.module.optimizer", "open"), ("stage.module.scheduler", "copy")]
# a stage-1 checkpoint: its segmenter is built; the rest of its config is checked all the same
SEGMENTATION_NODES = [("segmenter", "open"), ("segmenter.loss", "copy"), ("backbone", "open"), ("data", "hub"),
                      ("trainer", "open"), ("callbacks.model_checkpoint", "copy"), ("logger.csv", "open")]


def assert_refused(err: pytest.ExceptionInfo, ckpt: Path, key: str, target: str) -> None:
    msg = str(err.value)
    assert str(ckpt) in msg and f"{key}=" in msg and target in msg and "Nothing was" in msg, msg


def run_eval(runs, ckpt: Path, out: Path, **data):
    cfg = copy.deepcopy(runs["eval"])
    cfg.update(checkpoint=str(ckpt), output_dir=str(out))
    cfg["data"].update(data)
    return evaluate(cfg)


def run_predict(runs, ckpt: Path, out: Path):
    return predict({**copy.deepcopy(runs["predict"]), "checkpoint": str(ckpt), "output": str(out)})


def run_train(runs, out: Path, **overrides):
    cfg = copy.deepcopy(runs["fc_cfg"] if "segmenter_ckpt" in overrides else runs["seg_cfg"])
    cfg["paths"]["output_dir"] = str(out)
    if "segmenter_ckpt" in overrides:
        cfg["stage"]["segmenter_ckpt"] = str(overrides["segmenter_ckpt"])
    cfg["ckpt_path"] = str(overrides["ckpt_path"]) if "ckpt_path" in overrides else None
    return train(cfg)


def test_every_target_df3s_conf_names_is_allowlisted_and_nothing_else():
    """The allowlist is explicit; this keeps it in step with conf/ (a new group file names a new class here)."""
    targets, modules = set(), set()

    def walk(node, key=""):
        if isinstance(node, dict):
            if "_target_" in node:
                (modules if key == "stage.module" else targets).add(node["_target_"])
            for k, v in node.items():
                walk(v, f"{key}.{k}" if key else k)
        elif isinstance(node, list):
            for v in node:
                walk(v, key)

    for path in CONF_DIR.rglob("*.yaml"):
        walk(OmegaConf.to_container(OmegaConf.load(path), resolve=False))
    assert targets == set(ALLOWED_TARGETS) and modules == set(ALLOWED_MODULES)


def test_the_crafted_nodes_are_real_attacks(tmp_path, victim):
    """Built the way the rebuild used to build them, the nodes these tests plant do destroy the file."""
    instantiate(foreign("open", victim)).close()
    assert victim.read_text() == ""
    victim.write_text(PRECIOUS)
    instantiate(foreign("copy", victim))
    assert victim.read_text() == ""


def test_genuine_checkpoints_carry_the_schema_version_and_load(runs):
    ckpt = torch.load(runs["fc"], weights_only=True)
    assert ckpt["hyper_parameters"][VERSION_KEY] == CONFIG_VERSION == 4
    module, run_cfg = load_forecasting(runs["fc"], horizon="short")
    assert module.segmenter is not None and run_cfg["data"]["generate"] is False


def test_checkpoints_from_before_the_version_key_load_and_newer_ones_are_named(runs, tmp_path):
    old = craft(runs["fc"], tmp_path / "v1.ckpt", "seed", 0, version=None)
    module, _ = load_forecasting(old, horizon="short")
    genuine, _ = load_forecasting(runs["fc"], horizon="short")
    for (k, a), b in zip(module.state_dict().items(), genuine.state_dict().values()):
        assert torch.equal(a, b), k
    new = craft(runs["fc"], tmp_path / "v9.ckpt", "seed", 0, version=9)
    with pytest.raises(ValueError, match=rf"{VERSION_KEY}=9, but this df3 reads .* versions 1 to 4.*upgrade df3"):
        load_forecasting(new)


def test_a_stored_key_this_df3_does_not_know_is_named(runs, tmp_path):
    """A checkpoint written by another df3 (here its loss node has a key this version lacks) gets an error naming
    the part and the key, not Hydra's bare instantiation traceback."""
    other = craft(runs["fc"], tmp_path / "other.ckpt", "loss.lambda_other", 0.0)
    with pytest.raises(ValueError, match=r"does not build its 'loss' with this df3: .*lambda_other.*another version"):
        load_forecasting(other, horizon="short")


def test_a_version_2_checkpoint_is_upgraded_to_the_module_node_and_loads_the_same(runs, tmp_path):
    """Before version 3 the stored config named the module by a string and kept the optimiser as stage.optim."""
    ckpt = torch.load(runs["fc"], weights_only=True)
    stage = ckpt["hyper_parameters"]["cfg"]["stage"]
    node = stage.pop("module")
    stage["module"] = node["_target_"]
    stage["optim"] = {"lr": node["optimizer"]["lr"], "weight_decay": node["optimizer"]["weight_decay"],
                      "warmup": node["scheduler"]["warmup"]}
    ckpt["hyper_parameters"][VERSION_KEY] = 2
    torch.save(ckpt, tmp_path / "v2.ckpt")
    module, run_cfg = load_forecasting(tmp_path / "v2.ckpt", horizon="short")
    assert run_cfg["stage"]["module"] == node and "optim" not in run_cfg["stage"]
    genuine, _ = load_forecasting(runs["fc"], horizon="short")
    for (k, a), b in zip(module.state_dict().items(), genuine.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    bad = craft(tmp_path / "v2.ckpt", tmp_path / "bad.ckpt", "stage.module", "builtins.exec", version=2)
    with pytest.raises(UntrustedConfigError, match="stage.module='builtins.exec'"):
        load_forecasting(bad)


@pytest.mark.parametrize("entry", ["eval", "predict"])
@pytest.mark.parametrize("key,kind", FORECASTING_NODES)
def test_eval_and_predict_refuse_a_foreign_target(runs, tmp_path, victim, entry, key, kind):
    for version in (CONFIG_VERSION, None):  # a version-1 file (no key) gets the same checks
        bad = craft(runs["fc"], tmp_path / "bad.ckpt", key, foreign(kind, victim), version)
        out = tmp_path / "out"
        with pytest.raises(UntrustedConfigError) as err:
            run_eval(runs, bad, out) if entry == "eval" else run_predict(runs, bad, out)
        assert_refused(err, bad, f"{key}._target_", foreign(kind, victim)["_target_"])
        assert victim.read_text() == PRECIOUS and not out.exists()


@pytest.mark.parametrize("entry", ["eval", "predict", "segmenter_ckpt", "ckpt_path"])
def test_a_foreign_stage_module_is_refused_everywhere(runs, tmp_path, entry):
    genuine = runs["seg"] if entry in ("segmenter_ckpt", "ckpt_path") else runs["fc"]
    bad = craft(genuine, tmp_path / "bad.ckpt", "stage.module._target_", "builtins.exec")
    out = tmp_path / "out"
    with pytest.raises(UntrustedConfigError) as err:
        {"eval": lambda: run_eval(runs, bad, out), "predict": lambda: run_predict(runs, bad, out),
         "segmenter_ckpt": lambda: run_train(runs, out, segmenter_ckpt=bad),
         "ckpt_path": lambda: run_train(runs, out, ckpt_path=bad)}[entry]()
    assert_refused(err, bad, "stage.module._target_", "builtins.exec")


@pytest.mark.parametrize("key,kind", SEGMENTATION_NODES)
def test_stage2_training_refuses_a_crafted_segmenter_ckpt(runs, tmp_path, victim, key, kind):
    bad = craft(runs["seg"], tmp_path / "seg.ckpt", key, foreign(kind, victim))
    with pytest.raises(UntrustedConfigError) as err:
        run_train(runs, tmp_path / "run", segmenter_ckpt=bad)
    assert_refused(err, bad, f"{key}._target_", foreign(kind, victim)["_target_"])
    assert "stage.segmenter_ckpt=" in str(err.value) and victim.read_text() == PRECIOUS


@pytest.mark.parametrize("key,kind", SEGMENTATION_NODES[:4])
def test_resuming_refuses_a_crafted_checkpoint_before_writing_anything(runs, tmp_path, victim, key, kind):
    bad = craft(runs["seg"], tmp_path / "last.ckpt", key, foreign(kind, victim))
    out = tmp_path / "run"
    with pytest.raises(UntrustedConfigError) as err:
        run_train(runs, out, ckpt_path=bad)
    assert_refused(err, bad, f"{key}._target_", foreign(kind, victim)["_target_"])
    assert victim.read_text() == PRECIOUS and not out.exists()


def test_resuming_refuses_checkpoint_callback_state_naming_files_outside_its_folder(runs, tmp_path, victim):
    """Lightning deletes superseded checkpoints by the names the restored ModelCheckpoint state holds."""
    ckpt = torch.load(runs["seg"], weights_only=True)
    dirpath = str(tmp_path / "run" / "checkpoints")
    for escape in (str(victim), f"{dirpath}/../../{victim.name}"):  # the second passes Lightning's own check
        ckpt["callbacks"] = {"ModelCheckpoint{'monitor': 'val/miou'}": {
            "dirpath": dirpath, "best_model_path": "", "best_model_score": None, "kth_best_model_path": "",
            "best_k_models": {}, "last_model_path": escape}}
        torch.save(ckpt, tmp_path / "last.ckpt")
        with pytest.raises(UntrustedConfigError, match=r"last_model_path=.* is not inside that callback's dirpath"):
            run_train(runs, tmp_path / "run", ckpt_path=tmp_path / "last.ckpt")
        assert victim.read_text() == PRECIOUS and not (tmp_path / "run").exists()


def test_a_data_root_from_the_file_is_never_written(runs, tmp_path, victim):
    """The stored data.root points at a folder of the user's with a leftover the generator would remove."""
    root = tmp_path / "photos" / "world"
    leftover = root.parent / "world.tmp-999999999"  # no such process: generate() would rmtree it
    leftover.mkdir(parents=True)
    (leftover / "keep.txt").write_text(PRECIOUS)
    bad = craft(runs["fc"], tmp_path / "bad.ckpt", "data.root", str(root))
    with pytest.raises(FileNotFoundError, match=r"data.root=.*photos/world' holds no synthetic world.*command line"):
        run_eval(runs, bad, tmp_path / "out")
    assert (leftover / "keep.txt").read_text() == PRECIOUS and not root.exists()
    assert sorted(p.name for p in (tmp_path / "photos").iterdir()) == ["world.tmp-999999999"]
    # the user's own data.root is theirs to write: the rebuilt config generates there (and only there)
    _, run_cfg = load_forecasting(bad, data_overrides={"root": str(tmp_path / "mine")}, horizon="short")
    assert run_cfg["data"]["root"] == str(tmp_path / "mine") and run_cfg["data"]["generate"] is True
    empty = tmp_path / "empty"
    with pytest.raises(FileNotFoundError, match="holds no synthetic world"):
        DF3DataModule(empty, synthetic=runs["fc_cfg"]["data"]["synthetic"], generate=False).setup("validate")
    assert not empty.exists()


@pytest.mark.parametrize("key,value,expected", [
    ("data.root", "${oc.env:DF3_TEST_TARGET_DIR}", "is an interpolation"),
    ("backbone.checkpoint", "${oc.env:HOME}/weights.pth", "is an interpolation"),
    ("backbone.model_kwargs.trust_remote_code", True, "runs Python code shipped with a model repository"),
    ("backbone.model_kwargs.cache_dir", "/tmp/elsewhere", "chooses where downloads are written"),
])
def test_interpolations_and_code_fetching_keys_in_a_stored_config_are_refused(runs, tmp_path, monkeypatch,
                                                                                key, value, expected):
    monkeypatch.setenv("DF3_TEST_TARGET_DIR", str(tmp_path / "victim_dir"))
    bad = craft(runs["fc"], tmp_path / "bad.ckpt", key, value)
    for run in (run_eval, run_predict):
        with pytest.raises(UntrustedConfigError, match=expected) as err:
            run(runs, bad, tmp_path / "out")
        assert str(bad) in str(err.value) and f"{key}=" in str(err.value)
    assert not (tmp_path / "victim_dir").exists() and not (tmp_path / "out").exists()



@pytest.fixture(scope="module")
def readout_ckpt(runs):
    """A genuine stage=readout checkpoint (untrained depth and normal heads) on the runs' backbone."""
    from df3.lit.build import build_module

    cfg = plain(compose_train(["stage=readout", *TINY, f"paths.data_dir={runs['tmp'] / 'data'}",
                               f"paths.output_dir={runs['tmp'] / 'readout'}"]))
    return save_module(build_module(cfg), runs["tmp"] / "readout.ckpt")


@pytest.mark.parametrize("entry", ["readout_ckpt", "predict"])
@pytest.mark.parametrize("key,kind", [("readout", "open"), ("backbone", "copy"), ("data", "hub"),
                                      ("stage.module.optimizer", "open")])
def test_a_crafted_readout_checkpoint_is_refused_like_the_others(runs, readout_ckpt, tmp_path, victim, entry, key,
                                                                 kind):
    """The depth and normal read-out's checkpoint, at both places that take one: stage 2's stage.readout_ckpt and
    df3-predict's readout_ckpt."""
    bad = craft(readout_ckpt, tmp_path / "readout.ckpt", key, foreign(kind, victim))
    out = tmp_path / "out"
    with pytest.raises(UntrustedConfigError) as err:
        if entry == "readout_ckpt":
            cfg = copy.deepcopy(runs["fc_cfg"])
            cfg["paths"]["output_dir"], cfg["stage"]["readout_ckpt"] = str(out), str(bad)
            cfg["data"]["targets"] = ["depth", "normals"]
            train(cfg)
        else:
            predict({**copy.deepcopy(runs["predict"]), "checkpoint": str(runs["fc"]), "output": str(out),
                     "readout_ckpt": str(bad)})
    assert_refused(err, bad, f"{key}._target_", foreign(kind, victim)["_target_"])
    assert victim.read_text() == PRECIOUS


def test_load_segmenter_reads_a_stage1_file_onto_a_forecaster_and_refuses_another_backbone(runs, tmp_path):
    """df3.lit.build.load_segmenter (another read-out of the same forecasts, experiments/levers/stage1_readout.py):
    the file's trained tensors on the forecaster's own backbone, frozen; a stage 1 of another backbone is refused."""
    from df3.lit.build import build_module, load_segmenter

    fc = runs["fc_cfg"]
    module = build_module({**fc, "stage": {**fc["stage"], "segmenter_cfg": copy.deepcopy(fc["segmenter"])}})
    segmenter = load_segmenter(runs["seg"], module)
    stored = {k[len("segmenter."):]: v for k, v in torch.load(runs["seg"], weights_only=True)["state_dict"].items()
              if k.startswith("segmenter.") and ".backbone." not in f".{k}"}
    state = segmenter.state_dict()
    assert stored and all(torch.equal(state[k], v) for k, v in stored.items())
    assert segmenter.backbone is module.backbone and not any(p.requires_grad for p in segmenter.parameters())
    other = craft(runs["seg"], tmp_path / "other.ckpt", "backbone.model_kwargs.embed_dim", 32)
    with pytest.raises(ValueError, match="was trained on backbone"):
        load_segmenter(other, module)
