"""The demo's stage 2, pinned: a few training steps of the demo's recipe (``experiment=demo``) and of the action
extension's (``experiment=actions``) on a small world, compared with values stored in ``tests/golden/``.

A refactor that moves code must not move a number: these steps run the shipped backbone, the shipped stage 1,
the real datamodule and a real Lightning Trainer with ``trainer.deterministic`` and one torch thread, and the
stored losses and parameters are compared bit for bit (to 1e-5 relative on another CPU or torch, which the
record names). ``python tests/test_golden.py`` rewrites the records from the code as it is.
"""

from __future__ import annotations

import csv
import json
import platform
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from df3.cli.runner import train
from df3.config import ASSETS_DIR, CONF_DIR
from df3.lit.checkpoint import CONFIG_VERSION, upgrade_state_dict

GOLDEN = Path(__file__).parent / "golden"
STEPS = 4
RUNS = {
    "demo": ["experiment=demo"],
    "actions": ["experiment=actions"],
}
SMALL = [
    "stage=forecasting", f"stage.segmenter_ckpt={ASSETS_DIR / 'tiny_segmenter_synthetic.ckpt'}",
    "data.synthetic.num_sequences.train=2", "data.synthetic.num_sequences.val=1", "data.batch_size=2",
    f"trainer.max_steps={STEPS}", "++trainer.limit_val_batches=0", "++trainer.deterministic=true",
    "trainer.log_every_n_steps=1", "trainer.enable_progress_bar=false", "callbacks.progress_bar=null",
    "stage.feature_cache=false", "stage.context_cache=false",
]


def machine() -> dict:
    return {"torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
            "python": platform.python_version()}


def golden_run(name: str, data_dir: Path, out_dir: Path) -> dict:
    """``STEPS`` stage-2 steps of run ``name`` -> per-step losses, and every trained tensor's sum, |sum| and
    first values, by state-dict key."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            cfg = compose("train", overrides=[*RUNS[name], *SMALL, f"paths.data_dir={data_dir}",
                                              f"paths.output_dir={out_dir / name}"])
        summary = train(cfg)
    finally:
        torch.set_num_threads(threads)
    with open(out_dir / name / "csv" / "metrics.csv") as f:
        losses = [float(r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")]
    state = summary["module"].forecaster.state_dict()
    params = {k: [float(v.double().sum()), float(v.double().abs().sum()), v.flatten()[:3].tolist()]
              for k, v in state.items() if not k.startswith("backbone.")}
    return {"steps": summary["global_step"], "losses": losses, "params": params}


def close(a, b, exact: bool) -> bool:
    if isinstance(a, list):
        return len(a) == len(b) and all(close(x, y, exact) for x, y in zip(a, b))
    return a == b if exact else abs(a - b) <= 1e-5 * max(1.0, abs(b))


@pytest.mark.parametrize("name", list(RUNS))
def test_stage2_steps_match_the_record(name, tmp_path_factory):
    record = json.loads((GOLDEN / f"stage2_{name}.json").read_text())
    # the record's keys under this version's names (a checkpoint of the record's version loads the same way)
    keys = upgrade_state_dict({f"forecaster.{k}": k for k in record["params"]}, record.get("config_version", 3))
    record["params"] = {k.removeprefix("forecaster."): record["params"][v] for k, v in keys.items()}
    now = golden_run(name, tmp_path_factory.mktemp("data"), tmp_path_factory.mktemp("out"))
    exact = record["machine"]["torch"] == machine()["torch"] and record["machine"]["cpu"] == machine()["cpu"]
    assert now["steps"] == record["steps"] == STEPS
    assert sorted(now["params"]) == sorted(record["params"])  # the same state-dict keys
    assert close(now["losses"], record["losses"], exact), (now["losses"], record["losses"])
    wrong = [k for k in record["params"] if not close(now["params"][k], record["params"][k], exact)]
    assert not wrong, f"parameters differ from tests/golden/stage2_{name}.json: {wrong}"


if __name__ == "__main__":
    import tempfile

    GOLDEN.mkdir(exist_ok=True)
    for run in (sys.argv[1:] or list(RUNS)):
        with tempfile.TemporaryDirectory() as tmp:
            result = golden_run(run, Path(tmp) / "data", Path(tmp) / "out")
        result["machine"] = machine()
        result["config_version"] = CONFIG_VERSION
        (GOLDEN / f"stage2_{run}.json").write_text(json.dumps(result, indent=1) + "\n")
        print(run, result["steps"], result["losses"])
