"""df3-report <run or multirun dir> [out dir]: the paper's Tables I, II and III as markdown and CSV."""

import argparse
from pathlib import Path

from df3.eval.results import collect_runs, write_report


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="df3-report", description=__doc__)
    p.add_argument("root", help="a run folder or a Hydra multirun folder (searched for results.json)")
    p.add_argument("--out", default=None, help="where to write report.md and the CSVs (default: ROOT)")
    args = p.parse_args(argv)
    runs = collect_runs(args.root)
    print(write_report(runs, Path(args.out or args.root)))


if __name__ == "__main__":
    main()
