"""df3-bench: GFLOPs, parameters, latency and peak memory of DF³ and its baselines, composed from conf/bench.yaml."""

import hydra
from omegaconf import DictConfig, OmegaConf

from df3.bench import run_bench
from df3.config import conf_dir


@hydra.main(config_path=conf_dir(), config_name="bench", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    bench = OmegaConf.to_container(cfg.bench, resolve=True)
    run_bench(bench, bench["output"] or HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
