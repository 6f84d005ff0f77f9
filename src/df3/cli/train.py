"""df3-train: one stage (pretrain | segmentation | forecasting) composed from conf/train.yaml."""

import hydra
from omegaconf import DictConfig

from df3.cli.runner import run_recording_failures, train
from df3.config import conf_dir


@hydra.main(config_path=conf_dir(), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_recording_failures(train, cfg)


if __name__ == "__main__":
    main()
