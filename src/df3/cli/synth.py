"""df3-synth: write the synthetic moving-city world in the Cityscapes layout.

    df3-synth [root=data/synthetic_city-<id>] [seed=0] [num_sequences.train=48] [label_all_frames=true] ...
    df3-synth stats_only=true [patch_size=8] [context_stride=3]   # the motion statistics alone, from the plans
    df3-synth bench=true            # also print dataloader samples/s for forecasting batches
    df3-synth counterfactual=true   # also the counterfactual set: every val snippet driven as logged, braking to a
                                    # stop and at twice the speed after its context (<root>/counterfactual/)
    df3-synth format=video [fps=17] [crf=17] [lossless=false]   # the world as mp4 videos for data=video, at fps
                                    # (root default data/<world folder>-video<fps>; df3.data.synthetic.video)

Every run prints the world's statistics in patch units (patch_size: the backbone's patch, 8 for the shipped
small ViT; 16 on the paper's DINOv3 at 768x768 windows): per-cell displacement per context step of the static
world and of moving objects, entries and exits, how much of the next frame was in view, object sizes in cells.

Overrides are `key=value` on top of the `synthetic` node of conf/data/synthetic.yaml (or the dataclass
defaults of df3.data.synthetic.SyntheticCityConfig when that file is absent).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from omegaconf import OmegaConf

from df3.bench.timing import dataloader_throughput
from df3.config import CONF_DIR
from df3.data.synthetic import (
    SyntheticCityConfig,
    default_config,
    format_statistics,
    generate,
    motion_statistics,
    world_dir_name,
    write_counterfactuals,
)
from df3.data.synthetic.video import video_dir_name, write_videos
from df3.data.vehicle import FPS

DATA_DIR = "data"  # the default root is data/<world_dir_name(config)>, where df3-train's data=synthetic looks
CLI_KEYS = {"root", "bench", "stats_only", "patch_size", "context_stride", "counterfactual", "format", "fps", "crf",
            "lossless"}
FORMATS = ("png", "video")


def _yaml_defaults() -> dict:
    """The `synthetic` node of df3's conf/data/synthetic.yaml (package data), else the dataclass."""
    path = CONF_DIR / "data" / "synthetic.yaml"
    if path.is_file():
        node = OmegaConf.load(path).get("synthetic")
        if node is not None:
            return OmegaConf.to_container(node, resolve=True)  # image_size: the data group's (${..image_size})
    return default_config().to_dict()


def parse(argv: Sequence[str]) -> tuple[SyntheticCityConfig, dict]:
    """key=value overrides -> (generator config, CLI options root/bench/stats_only)."""
    bad = [a for a in argv if "=" not in a]
    if bad:
        raise SystemExit(f"df3-synth: arguments must be key=value, got {bad}; see `df3-synth --help`")
    overrides = OmegaConf.from_dotlist(list(argv))
    options = {"root": None, "bench": False, "stats_only": False, "patch_size": 8, "context_stride": 3,
               "counterfactual": False, "format": "png", "fps": float(FPS), "crf": 17, "lossless": False}
    for key in CLI_KEYS & set(overrides):
        options[key] = overrides.pop(key)
    if options["format"] not in FORMATS:
        raise SystemExit(f"df3-synth: format={options['format']!r}; expected one of {list(FORMATS)}")
    if options["format"] == "png" and float(options["fps"]) != FPS:
        raise SystemExit(f"df3-synth: fps={options['fps']} needs format=video; the Cityscapes-layout tree is at "
                         f"Cityscapes' {FPS} fps")
    if options["format"] == "video" and (options["bench"] or options["counterfactual"]):
        raise SystemExit("df3-synth: bench=true and counterfactual=true read the PNG tree (format=png)")
    merged = OmegaConf.merge(OmegaConf.create(_yaml_defaults()), overrides)
    cfg = SyntheticCityConfig.from_dict(OmegaConf.to_container(merged))
    if options["root"] is None:
        name = (world_dir_name(cfg) if options["format"] == "png" else
                video_dir_name(cfg, float(options["fps"]), bool(options["lossless"])))
        options["root"] = f"{DATA_DIR}/{name}"
    return cfg, options


def main(argv: Sequence[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        print("generator keys:", ", ".join(default_config().to_dict()))
        return
    cfg, options = parse(argv)
    if options["format"] == "video" and not options["stats_only"]:
        write_videos(cfg, options["root"], float(options["fps"]), int(options["crf"]), bool(options["lossless"]),
                     verbose=True)
    elif not options["stats_only"]:
        root = generate(cfg, options["root"], verbose=True)
        if options["counterfactual"]:
            write_counterfactuals(cfg, root, stride=int(options["context_stride"]), verbose=True)
    print(format_statistics(motion_statistics(cfg, int(options["patch_size"]), int(options["context_stride"]))))
    if options["stats_only"]:
        return
    if options["bench"]:
        dataloader_throughput(root, synthetic=cfg)


if __name__ == "__main__":
    main()
