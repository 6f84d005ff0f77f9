"""df3-actions (python -m df3.cli.actions): train observation-only and action-conditioned DF³ on the embedded
default, measure them and draw the forecasts under candidate actions (df3.actions.measure; docs/actions.md).
Overrides are Hydra's, e.g.

    df3-actions                                                   # the measurement docs/actions.md quotes
    python -m df3.cli.actions 'actions.overrides=["trainer.max_steps=2"]' actions.output_dir=/tmp/a   # a smoke run
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from df3.actions.forecaster import is_conditioned
from df3.actions.measure import candidate_figure, format_measurement, measure, write_measurement
from df3.cli.pipeline import _stage
from df3.config import conf_dir
from df3.data import synthetic
from df3.data.cityscapes import HORIZONS
from df3.lit.build import load_forecasting

log = logging.getLogger("df3.actions")


def run_actions(cfg: DictConfig) -> dict:
    t0 = time.time()
    a = cfg.actions
    out = Path(a.output_dir).resolve()
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    runs = [str(name) for name in a.runs]
    unknown = [n for n in runs if n not in a.run_overrides]
    if not runs or unknown or len(set(runs)) != len(runs):
        raise ValueError(f"actions.runs={runs}: expected each of {sorted(a.run_overrides)} at most once "
                         "(actions.run_overrides says what each trains with)")
    modules = {}
    for name in runs:
        saved = out / "checkpoints" / f"forecaster_{name}.ckpt"
        if a.get("reuse") and saved.is_file():  # measure again without training again
            log.info("%s: reusing %s (actions.reuse=true)", name, saved)
            modules[name] = load_forecasting(saved)[0]
            continue
        res = _stage(f"forecasting_{name}", [*a.forecasting, *a.run_overrides[name], *a.overrides,
                                             f"stage.segmenter_ckpt={a.segmenter_ckpt}"], out)
        shutil.copyfile(res["checkpoint"], out / "checkpoints" / f"forecaster_{name}.ckpt")
        modules[name] = res["module"]
    data = next(iter(modules.values())).run_config["data"]
    drives = list(dict.fromkeys(["logged", *a.alternatives]))  # the counterfactual set always holds the logged drive
    if a.alternatives:
        synthetic.write_counterfactuals(data["synthetic"], data["root"], horizons=list(a.horizons), alternatives=drives,
                                stride=int(data["eval_stride"]), num_context=int(data["num_context"]), verbose=True)
    result = measure(modules, "off" if "off" in modules else None, list(a.horizons), list(a.alternatives),
                     int(a.bootstrap_draws), int(a.batch_size), bool(a.flops))
    figures = []
    if a.alternatives and a.get("figure_snippet") is not None:  # the forecasts under each drive, one snippet
        horizon = max(a.horizons, key=HORIZONS.__getitem__)
        for name, module in modules.items():
            if is_conditioned(module.forecaster):
                figures.append(str(candidate_figure(module, out / f"actions_candidates_{name}.png", horizon, drives,
                                                    int(a.figure_snippet))))
    minutes = (time.time() - t0) / 60
    result.update(minutes=round(minutes, 2), torch_threads=torch.get_num_threads(), runs=runs,
                  figures=figures, command="python -m df3.cli.actions " + " ".join(_overrides()))
    header = (f"# action-conditioned DF³ (python -m df3.cli.actions)\n\nworld {data['root']}; runs "
              f"{runs}; {minutes:.1f} min, {result['torch_threads']} torch threads")
    write_measurement(result, out, header)
    print(header + "\n\n" + format_measurement(result) + "".join(f"\nwrote {f}" for f in figures), flush=True)
    return result


def _overrides() -> list[str]:
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


@hydra.main(config_path=conf_dir(), config_name="actions", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_actions(cfg)


if __name__ == "__main__":
    main()
