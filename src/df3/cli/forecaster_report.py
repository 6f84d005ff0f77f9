"""python -m df3.cli.forecaster_report: the forecaster's parameter budget, GFLOPs and latency (docs/forecaster.md)."""

import argparse

from df3.bench.forecaster import forecaster_report, format_report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m df3.cli.forecaster_report", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads for the latency (default: torch's)")
    args = parser.parse_args(argv)
    print(format_report(forecaster_report(args.repeats, args.threads), args.repeats))


if __name__ == "__main__":
    main()
