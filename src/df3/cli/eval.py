"""df3-eval checkpoint=<forecasting .ckpt> horizon=short|mid|both: the paper's rows for a trained forecaster."""

import hydra
from omegaconf import DictConfig

from df3.cli.runner import evaluate
from df3.config import conf_dir


@hydra.main(config_path=conf_dir(), config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
