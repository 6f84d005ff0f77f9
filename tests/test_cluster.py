"""Trainer presets and scale-out: every CPU trainer preset runs a fast_dev_run, every GPU preset composes, and
hydra/launcher=slurm composes into the sbatch script that submitit writes (no cluster here: a stand-in `sbatch`
keeps the script and refuses the job)."""

from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from df3.cli.runner import train
from df3.config import CONF_DIR
from test_pipeline import TINY, compose_train, run_cli

# the tiny run without the progress-bar overrides of TINY: each preset brings its own bar settings
TINY_OWN_BAR = [o for o in TINY if not o.startswith(("callbacks.progress_bar", "trainer.enable_progress_bar"))]
PRESETS = sorted(p.stem for p in (CONF_DIR / "trainer").glob("*.yaml"))
GPU_ACCELERATORS = ("gpu", "cuda")


def preset(name: str) -> dict:
    cfg = compose_train([f"trainer={name}", "paths.output_dir=/tmp/x"])
    return OmegaConf.to_container(cfg.trainer, resolve=True)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def test_presets_are_cpu_or_gpu():
    kinds = {name: preset(name)["accelerator"] for name in PRESETS}
    assert {"cpu", "debug", "ddp", "gpu"} <= set(kinds), kinds
    assert all(k in ("cpu", "auto", *GPU_ACCELERATORS) for k in kinds.values()), kinds


@pytest.mark.parametrize("name", [n for n in PRESETS if preset(n)["accelerator"] in GPU_ACCELERATORS])
def test_gpu_preset_composes(name):
    trainer = preset(name)
    assert trainer["_target_"] == "lightning.Trainer" and isinstance(trainer["devices"], int)
    assert trainer["num_nodes"] == 1 and trainer["precision"] == "bf16-mixed"


@pytest.mark.parametrize("name", [n for n in PRESETS if preset(n)["accelerator"] not in GPU_ACCELERATORS])
def test_cpu_preset_runs_a_fast_dev_run(name, tmp_path, data_dir):
    """One train and one val batch with the preset as it is (its progress bar included); a DDP preset runs
    through the console script (Lightning relaunches the script once per process)."""
    args = ["stage=segmentation", *TINY_OWN_BAR, f"paths.data_dir={data_dir}", f"trainer={name}",
            "trainer.fast_dev_run=true"]
    if "ddp" in str(preset(name).get("strategy")):
        run_cli("df3-train", *args, "hydra.run.dir=run", cwd=tmp_path)
        summary = json.loads((tmp_path / "run" / "metrics.json").read_text())
    else:
        summary = train(compose_train([*args, f"paths.output_dir={tmp_path}"]))
    assert summary["global_step"] == 1 and "val/miou" in summary["metrics"]


def test_slurm_launcher_writes_the_sbatch_script_of_the_trainer(tmp_path):
    """hydra/launcher=slurm through the real submitit: tasks per node and nodes are the trainer's devices and
    num_nodes, requeue is Lightning's (SIGUSR1), one array job for the grid."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    # stand-ins: submitit looks for srun before it builds the job; sbatch keeps the script, then refuses
    for name, body in {"srun": "exit 1",
                       "sbatch": 'cp "$1" "$SBATCH_COPY"\necho "sbatch: no SLURM here" >&2\nexit 1'}.items():
        (bin_dir / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_dir / name).chmod(0o755)
    copy = tmp_path / "job.sbatch"
    proc = run_cli("df3-train", "-m", "hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                   "hydra.launcher.timeout_min=600", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2",
                   "fusion=concat,warp_xcorr", "hydra.sweep.dir=sweep", cwd=tmp_path, check=False,
                   env_extra={"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "SBATCH_COPY": str(copy)})
    assert proc.returncode != 0 and copy.is_file(), proc.stderr[-3000:]
    flags = dict(re.findall(r"^#SBATCH --([\w-]+)=(\S+)$", copy.read_text(), re.M))
    assert flags["nodes"] == "2" and flags["ntasks-per-node"] == "4" and flags["gpus-per-node"] == "4", flags
    assert flags["partition"] == "gpu" and flags["time"] == "600" and flags["signal"] == "USR1@120", flags
    assert flags["array"] == "0-1%2", flags  # the two fusion jobs
    assert "srun" in copy.read_text() and "submitit.core._submit" in copy.read_text()
    assert (tmp_path / "sweep" / ".submitit").is_dir()


def test_slurm_launcher_config_follows_the_trainer():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=8",
                                          "trainer.num_nodes=3"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.tasks_per_node, launcher.gpus_per_node, launcher.nodes) == (8, 8, 3)
    assert launcher.max_num_timeout == 0 and launcher.additional_parameters.signal == "USR1@120"
    assert Path(CONF_DIR / "hydra" / "launcher" / "slurm.yaml").is_file()


def test_float32_matmul_precision_acts_on_cuda_only():
    import lightning as L
    import torch

    from df3.lit.callbacks import Float32MatmulPrecision

    before = torch.get_float32_matmul_precision()
    Float32MatmulPrecision("high").setup(L.Trainer(accelerator="cpu", logger=False), None, "fit")
    assert torch.get_float32_matmul_precision() == before  # a CPU trainer: left as it was
    with pytest.raises(ValueError, match="callbacks.float32_matmul_precision.precision='tf32'"):
        Float32MatmulPrecision("tf32")


def test_requeued_run_resumes_from_its_last_checkpoint(tmp_path, data_dir):
    """What docs/cluster.md sets on clusters that preempt with SIGTERM only: the same run started again in the
    same run dir with ckpt_path=last resumes from its newest checkpoints/last.ckpt; the first start has none."""
    import torch

    args = ["stage=segmentation", *TINY, f"paths.data_dir={data_dir}", f"paths.output_dir={tmp_path}",
            "ckpt_path=last", "+callbacks.model_checkpoint.every_n_train_steps=1", "schedule.segmentation.val_every=5"]
    assert train(compose_train([*args, "trainer.max_steps=2"]))["global_step"] == 2  # a fresh start
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 2
    assert train(compose_train([*args, "trainer.max_steps=3"]))["global_step"] == 3  # went on from step 2
    with open(tmp_path / "csv" / "metrics.csv") as f:  # the second start's log: nothing before the checkpoint
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps and min(steps) >= 2
