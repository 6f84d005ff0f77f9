"""The own-camera proof's table (experiments/video.sh): DF³ − copy-last of every run, scored with labels on the PNG
tree's val split, by training source, with each source's mean over seeds and its range.

    python experiments/video_report.py outputs/video <PNG-trained run dirs ...>

Each source's mean is set against the PNG-trained runs' range (min to max over their seeds), in each metric at each
horizon: "within" the range, "above" it (better), or "below" it by how much. Writes <dir>/report.md and prints it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

METRICS = (("short", "miou"), ("short", "mo_miou"), ("mid", "miou"), ("mid", "mo_miou"))
HEADER = ["t+1 mIoU", "t+1 MO", "t+3 mIoU", "t+3 MO"]


def gains(run: Path) -> tuple[int, list[float]]:
    """(seed, DF³ − copy-last per METRICS) of one run from its eval_png/results.json."""
    result = json.loads((run / "eval_png" / "results.json").read_text())
    rows = {(r["method"], r["horizon"]): r for r in result["rows"]}
    return int(result["config"]["seed"]), [rows["df3", h][m] - rows["copy_last", h][m] for h, m in METRICS]


def main(out: Path, png_runs: list[Path]) -> str:
    sources = {"PNG tree (17 fps)": png_runs, "videos, 17 fps": sorted(out.glob("fps17/*/")),
               "videos, 34 fps (context_step_s unchanged)": sorted(out.glob("fps34/*/")),
               "videos, 17 fps, lossless": sorted(out.glob("lossless17/*/"))}
    lines = ["| trained on | seed | " + " | ".join(HEADER) + " |", "|---|---|" + "---|" * len(HEADER)]
    summary, png = [], None
    for name, runs in sources.items():
        values = [gains(r) for r in runs if (r / "eval_png" / "results.json").is_file()]
        for seed, g in sorted(values):
            lines.append(f"| {name} | {seed} | " + " | ".join(f"{v:+.1f}" for v in g) + " |")
        if not values:
            continue
        cols = list(zip(*[g for _, g in values]))
        mean = [sum(c) / len(c) for c in cols]
        png = png or [(min(c), max(c)) for c in cols]
        where = ["within" if lo - 1e-9 <= m <= hi + 1e-9 else "above" if m > hi else f"below by {lo - m:.2f}"
                 for m, (lo, hi) in zip(mean, png)]
        summary.append(f"| {name} | {len(values)} | " + " | ".join(f"{m:+.2f} [{min(c):+.2f}, {max(c):+.2f}], {w}"
                                                                 for m, c, w in zip(mean, cols, where)) + " |")
    text = "\n".join(["DF³ − copy-last (points) on the PNG val split, per run:", "", *lines, "",
                      "Mean over seeds [min, max], and where the mean lies against the PNG-trained runs' range:", "",
                      "| trained on | seeds | " + " | ".join(HEADER) + " |", "|---|---|" + "---|" * len(HEADER),
                      *summary, ""])
    (out / "report.md").write_text(text)
    return text


if __name__ == "__main__":
    print(main(Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]))
