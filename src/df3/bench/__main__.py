"""python -m df3.bench --peak-rss METHOD --config CFG.json: one method's peak RSS in this process (what
df3-bench's CPU memory measure runs in a fresh process per method)."""

from df3.bench.memory import _main

if __name__ == "__main__":
    _main()
