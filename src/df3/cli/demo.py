"""df3-demo: synthetic world -> stage 1 (task queries) -> stage 2 (prediction queries) -> oracle / copy-last /
DF³ at t+1 and t+3, with results, checkpoints and figures under ``outputs/demo/``."""

import hydra
from omegaconf import DictConfig

from df3.cli.pipeline import run_demo
from df3.config import conf_dir


@hydra.main(config_path=conf_dir(), config_name="demo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_demo(cfg)


if __name__ == "__main__":
    main()
