"""How runs are composed: typed groups fail on a misspelt key or a wrong type at composition, naming the key;
values shared by groups are stated once; entry points that do not train carry no stage node."""

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from df3.config import CONF_DIR


def _compose(name: str, overrides=(), searchpath: str | None = None):
    extra = [f"hydra.searchpath=[file://{searchpath}]"] if searchpath else []
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(name, overrides=[*extra, *overrides])


def test_a_misspelt_key_in_an_experiment_file_fails_at_composition(tmp_path):
    (tmp_path / "experiment").mkdir()
    (tmp_path / "experiment" / "typo.yaml").write_text("# @package _global_\ndata:\n  batch_sise: 4\n"
                                                       "loss:\n  lambda_ncee: 0.0\n")
    with pytest.raises(Exception, match=r"Key 'batch_sise' not in 'DataSchema'"):
        _compose("train", ["experiment=typo"], searchpath=str(tmp_path))
    (tmp_path / "experiment" / "typo.yaml").write_text("# @package _global_\nloss:\n  lambda_ncee: 0.0\n")
    with pytest.raises(Exception, match=r"Key 'lambda_ncee' not in 'FeatureLossSchema'"):
        _compose("train", ["experiment=typo"], searchpath=str(tmp_path))


def test_a_wrong_type_fails_at_composition_naming_the_key():
    with pytest.raises(Exception, match="data.batch_size=abc") as err:
        _compose("train", ["data.batch_size=abc"])
    assert "could not be converted to Integer" in str(err.value.__cause__)
    with pytest.raises(Exception, match="lambda_nce"):
        _compose("train", ["loss.lambda_nce=[1,2]"])
    with pytest.raises(Exception, match="stage.segmenter_ckptt") as err:
        _compose("train", ["stage.segmenter_ckptt=x"])
    assert "Key 'segmenter_ckptt' not in 'ForecastingStageSchema'" in str(err.value.__cause__)
    with pytest.raises(Exception, match="stage.pca_batches=many"):  # each stage has its own schema
        _compose("train", ["model=foresight", "stage=foresight", "stage.pca_batches=many"])


def test_shared_values_are_stated_once():
    seg = _compose("train", ["stage=segmentation"])
    assert seg.data.train_mode == "segmentation" and list(seg.data.val_sets) == ["segmentation"]
    fc = _compose("train", ["stage=forecasting", "data.num_context=3"])
    assert fc.data.train_mode == "forecasting" and list(fc.data.val_sets) == ["eval_short", "eval_mid"]
    assert fc.model.num_context == 3  # model.num_context is data.num_context
    assert _compose("train", ["stage=forecasting", "data.val_sets=[eval_short]"]).data.val_sets == ["eval_short"]
    # the baseline's stages do not pick the model group: the user does
    assert _compose("train", ["stage=foresight"]).model._target_ == "df3.forecaster.DF3Forecaster"
    assert _compose("train", ["model=foresight", "stage=foresight"]).model.num_context == 4


def test_entry_points_that_do_not_train_carry_no_stage_node():
    for name, overrides in (("eval", ["checkpoint=x"]), ("predict", ["input=x"])):
        cfg = _compose(name, overrides)
        assert "stage" not in cfg and cfg.task_name == name
    ev = OmegaConf.to_container(_compose("eval", ["checkpoint=x", "paths.output_dir=out"]).trainer, resolve=True)
    assert ev["max_epochs"] == 1 and ev["check_val_every_n_epoch"] == 1
    assert _compose("train", ["stage=segmentation"]).task_name == "segmentation"
