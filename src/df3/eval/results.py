"""Results files: ``results.json`` / ``results.md`` of one evaluation, and the paper-layout tables of many.

``results.json`` = ``{"rows": [{"method", "horizon", "miou", "mo_miou", "label_size", ...}], "config": {...},
"efficiency": {...}, "scoring": {"score_at", "label_size"}}``; ``results.md`` says at which resolution it scored.
df3-eval adds ``"features"`` (``PaperRows.compute_features``: the feature-level rows, DF³ − copy-last with its paired
bootstrap interval) and its section (``feature_section``); a set without labels has only that section in the markdown.
"""

from __future__ import annotations

import csv
import inspect
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from df3.fusion import FUSIONS
from df3.losses import FeatureLoss
from df3.utils.motion import DIS_ESTIMATORS

METHOD_NAMES = {"oracle": "Oracle (upper bound)", "copy_last": "Copy-last", "df3": "DF³",
                "foresight": "DINO-Foresight-style"}


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# depth and normal columns in DINO-Foresight's order (segmentation, then depth δ1 / AbsRel, then normals m / 11.25°)
DENSE_COLUMNS = (("depth_delta1", "δ1", "{:.1f}"), ("depth_abs_rel", "AbsRel", "{:.3f}"),
                 ("normals_mean_angle", "normals m (°)", "{:.1f}"),
                 ("normals_within_11_25", "normals 11.25°", "{:.1f}"))


def rows_table(rows: Sequence[Mapping]) -> str:
    """One evaluation's rows: method × horizon with mIoU, MO-mIoU, the depth and normal columns of the tasks that
    were read out (``DENSE_COLUMNS``), and feature cosine."""
    dense = [c for c in DENSE_COLUMNS if any(r.get(c[0]) is not None for r in rows)]
    body = [(METHOD_NAMES.get(r["method"], r["method"]), r["horizon"], r.get("miou"), r.get("mo_miou"),
             *("–" if r.get(k) is None else f.format(r[k]) for k, _, f in dense),
             "–" if r.get("feature_cos") is None else f"{r['feature_cos']:.3f}") for r in rows]
    return markdown_table(["method", "horizon", "mIoU", "MO-mIoU", *(name for _, name, _ in dense), "feature cos"],
                          body)


def dense_section(differences: Sequence[Mapping]) -> str:
    """DF³ − copy-last in each depth and normal metric, with its paired bootstrap interval (``PaperRows.
    compute_dense``), one line per horizon and task."""
    units = {"abs_rel": 3, "rmse": 2, "delta1": 1, "mean_angle": 1, "within_11_25": 1}
    lines = ["## Depth and normals", ""]
    for d in differences:
        parts = [f"{k} {_signed(d[k], units[k])}" for k in units if k in d]
        b = next(d[k] for k in units if k in d)
        method, baseline = METHOD_NAMES.get(d["method"], d["method"]), METHOD_NAMES.get(d["baseline"], d["baseline"])
        lines.append(f"- {method} − {baseline}, {d['task']} at {d['horizon']} (t+{d['steps']}): {'; '.join(parts)} "
                     f"({b['level']:.0%} paired bootstrap over {d['samples']} samples, {b['draws']} draws; AbsRel, "
                     "RMSE and the angle: lower is better)")
    return "\n".join(lines) + "\n"


def scoring(rows: Sequence[Mapping], config: Mapping) -> dict | None:
    """Where the rows were scored: ``data.score_at`` of the run and the label resolution the metrics saw."""
    sizes = sorted({tuple(r["label_size"]) for r in rows if r.get("label_size")})
    if not sizes:
        return None
    data = config.get("data") or next((c["data"] for c in reversed(list(config.values()))
                                       if isinstance(c, Mapping) and "data" in c), {})  # a demo: {stage: config}
    return {"score_at": data.get("score_at", "model"), "label_size": [list(s) for s in sizes]}


def scoring_note(info: Mapping | None) -> str:
    if not info:
        return ""
    where = ("the labels' native resolution, logits upsampled bilinearly" if info["score_at"] == "native" else
             "the model's input resolution (data.image_size; labels resized with nearest neighbour where they differ)")
    sizes = " / ".join(f"{h}×{w}" for h, w in info["label_size"])
    return f"\nScored at {sizes}: {where} (data.score_at={info['score_at']}).\n"


def _signed(b: Mapping, digits: int) -> str:
    """A bootstrap dict as ``+0.031 [0.020, 0.040]``."""
    return f"{b['value']:+.{digits}f} [{b['low']:.{digits}f}, {b['high']:.{digits}f}]"


def _term(key: str) -> str:
    """A loss term's column: ``loss`` (the total), ``loss.cos``, ``loss.huber``, ...."""
    return key if key == "loss" else f"loss.{key}"


def feature_section(features: Mapping) -> str:
    """The feature-level rows (``PaperRows.compute_features``) as markdown: a table of feature cosine and the loss
    terms per method and horizon, then one line per horizon: DF³ − copy-last with its paired bootstrap interval."""
    rows = features["rows"]
    terms = list(rows[0]["loss"]) if rows else []
    body = [(METHOD_NAMES.get(r["method"], r["method"]), f"{r['horizon']} (t+{r['steps']})", r["samples"],
             f"{r['feature_cos']:.3f}", *(f"{r['loss'][k]:.4f}" for k in terms)) for r in rows]
    lines = ["## Feature level", "", markdown_table(["method", "horizon", "samples", "feature cos",
                                                     *map(_term, terms)], body), "",
             "Feature cos: the mean patch-token cosine to the backbone's features of the true future frame. Loss: the "
             "loss group's terms of each method's forecast against those features (copy-last forecasts the last "
             "context frame); for df3.losses.FeatureLoss, loss.cos is 1 − cosine and loss.huber the unweighted Huber "
             "term (patch and prefix tokens averaged), loss.nce the patch InfoNCE, loss = loss.cos + λ_huber · "
             "loss.huber + λ_nce · loss.nce. Means over the samples.", ""]
    for d in features["differences"]:
        b = d["feature_cos"]
        diffs = "; ".join([f"feature cos {_signed(b, 3)}",
                           *(f"{_term(k)} {_signed(v, 4)}" for k, v in d["loss"].items())])
        lines.append(f"- {METHOD_NAMES.get(d['method'], d['method'])} − "
                     f"{METHOD_NAMES.get(d['baseline'], d['baseline'])} at {d['horizon']} (t+{d['steps']}): {diffs} "
                     f"({b['level']:.0%} paired bootstrap over {d['samples']} samples, {b['draws']} draws)")
    return "\n".join(lines).rstrip() + "\n"


def write_results(out_dir: str | Path, rows: Sequence[Mapping], config: Mapping, efficiency: Mapping | None = None,
                  extra: Mapping | None = None, title: str = "df3 results", features: Mapping | None = None,
                  dense: Sequence[Mapping] | None = None) -> Path:
    """Write results.json and results.md into ``out_dir`` (written to a temp name, then renamed). ``features``:
    the feature-level rows (``PaperRows.compute_features``), a section after the table; the table is left out where
    no row has an mIoU (a set without labels)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info = scoring(rows, config)
    payload = {"rows": list(rows), "config": dict(config), "efficiency": dict(efficiency or {}),
               **({"scoring": info} if info else {}), **(extra or {}), **({"features": features} if features else {}),
               **({"dense": list(dense)} if dense else {})}
    markdown = f"# {title}\n\n{rows_table(rows)}\n{scoring_note(info)}"
    if dense:
        markdown = f"{markdown}\n{dense_section(dense)}"
    if features:
        markdown = (f"{markdown}\n{feature_section(features)}" if is_scored(rows) else
                    f"# {title}\n\nNo mIoU (no labelled sample, or no stage-1 segmenter): feature level only.\n\n"
                    f"{feature_section(features)}")
    for name, text in (("results.json", json.dumps(payload, indent=2, default=str)), ("results.md", markdown)):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    return out / "results.json"


def is_scored(rows: Sequence[Mapping]) -> bool:
    """Whether any row has an mIoU (a read-out scored on labels)."""
    return any(r.get("miou") is not None for r in rows)


def gap_closed(rows: Sequence[Mapping], horizon: str, metric: str, method: str = "df3") -> float | None:
    """Share of the copy-last → oracle gap that ``method`` closes, in percent."""
    by = {r["method"]: r for r in rows if r["horizon"] == horizon}
    try:
        o, c, d = by["oracle"][metric], by["copy_last"][metric], by[method][metric]
    except KeyError:
        return None
    return 100.0 * (d - c) / (o - c) if o - c > 1e-9 else None


# --------------------------------------------------------------------------------------------------------
# df3-report: many runs -> the paper's tables
# --------------------------------------------------------------------------------------------------------


def collect_runs(root: str | Path) -> list[dict]:
    """Every results.json under ``root`` (one run or a multirun folder), with failed jobs noted."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"no run or multirun folder at {root}")
    runs = []
    for path in sorted(root.rglob("results.json")):
        data = json.loads(path.read_text())
        data["path"] = str(path.parent)
        runs.append(data)
    for path in sorted(root.rglob("error.txt")):
        runs.append({"path": str(path.parent), "error": path.read_text().strip().splitlines()[-1:] or ["?"]})
    return runs


def _row(run: Mapping, method: str, horizon: str) -> Mapping | None:
    return next((r for r in run.get("rows", []) if r["method"] == method and r["horizon"] == horizon), None)


def _cfg(run: Mapping, *keys, default=None):
    node = run.get("config", {})
    for k in keys:
        if not isinstance(node, Mapping) or k not in node:
            return default
        node = node[k]
    return node


SPREAD_HEADER = ["runs", "half-range mIoU / MO"]


def _radii(run: Mapping) -> tuple[int, ...] | None:
    radii = _cfg(run, "fusion", "radii")
    return None if radii is None else tuple(int(r) for r in radii)


def _default(fusion: str, key: str):
    """A fusion constructor's default for ``key`` (the fusion registry is the one source of its keys)."""
    cls = FUSIONS.get(fusion)
    param = None if cls is None else inspect.signature(cls).parameters.get(key)
    return None if param is None else param.default


def _default_nce() -> float:
    return inspect.signature(FeatureLoss).parameters["lambda_nce"].default


def _over_seeds(rows: Sequence[Mapping]) -> list:
    """[mean mIoU, mean MO-mIoU, runs, half-range] of one table row's runs (several seeds, or one run)."""
    def mean(key):
        values = [r[key] for r in rows if r.get(key) is not None]
        return (sum(values) / len(values), (max(values) - min(values)) / 2) if values else (None, None)

    (miou, dm), (mo, dmo) = mean("miou"), mean("mo_miou")
    spread = "–" if len(rows) < 2 or dm is None else f"± {dm:.1f} / ± {dmo:.1f}" if dmo is not None else f"± {dm:.1f}"
    return [miou, mo, len(rows), spread]


PRIOR = "+ constant-velocity prior"  # fusion.flow_from_xcorr=true (fusion=warp_xcorr_prior), df3's extension
PIXEL_PRIOR = "+ pixel-flow prior"  # model.pixel_flow (df3.fusion.pixel_flow), df3's extension, with its estimator


def _fusion_label(run: Mapping) -> str:
    """A run's fusion as a table row names it: the fusion name, and the flow priors (df3's extensions) it has."""
    name = _cfg(run, "fusion", "name", default="") or ""
    if name and _cfg(run, "fusion", "flow_from_xcorr", default=False):
        name = f"{name} {PRIOR}"
    if name and _cfg(run, "model", "pixel_flow"):
        name = f"{name} {PIXEL_PRIOR} ({_cfg(run, 'model', 'pixel_flow')})"
    return name


def report_tables(runs: Sequence[Mapping]) -> dict[str, tuple[list[str], list[list]]]:
    """Tables I (main results), II (fusion ablation) and III (radius ablation) from a set of runs, and the
    multi-task table (segmentation, depth, normals) of the runs that read depth or normals."""
    ok = [r for r in runs if "rows" in r]
    tables: dict[str, tuple[list[str], list[list]]] = {}
    # Table I: oracle, copy-last, DF³ (and the baseline), short and mid, with efficiency columns where known.
    t1 = []
    for run in ok:
        eff = run.get("efficiency", {})
        for method in ("oracle", "copy_last", "df3", "foresight"):
            s, m = _row(run, method, "short"), _row(run, method, "mid")
            if not (s or m):
                continue
            e = eff.get(method, {}) if isinstance(eff, Mapping) else {}
            t1.append([METHOD_NAMES.get(method, method), _fusion_label(run),
                       (s or {}).get("miou"), (s or {}).get("mo_miou"), (m or {}).get("miou"), (m or {}).get("mo_miou"),
                       e.get("gflops"), e.get("latency_ms"), e.get("peak_mem_mb"), e.get("params_total")])
    tables["table1_main"] = (["method", "fusion", "short mIoU", "short MO-mIoU", "mid mIoU", "mid MO-mIoU",
                              "GFLOPs", "latency (ms)", "peak mem (MB)", "params"], t1)
    # Table II: fusion modes, short-term DF³; one row per (fusion, f_T shortcut, λ_nce), so that both readings of
    # the ablation (fusion.shortcut) and the loss.lambda_nce=0 row sit in one table. Each table varies one thing:
    # Table II takes the runs at their fusion's default radii, Table III the runs at the default shortcut and at the
    # λ_nce of the radius sweep.
    # Runs of one row under other seeds are averaged, and the row says how many and how far apart they were (the
    # spread a ranking must beat).
    order = ["concat", "attn", "warp", "xcorr", "warp_xcorr", f"warp_xcorr {PRIOR}",
             *(f"warp_xcorr {PIXEL_PRIOR} ({e})" for e in DIS_ESTIMATORS)]
    t2: dict[tuple, list[Mapping]] = {}
    for run in ok:
        base, name, row = _cfg(run, "fusion", "name"), _fusion_label(run), _row(run, "df3", "short")
        if base and row and _radii(run) in (None, _default(base, "radii")):
            shortcut, nce = bool(_cfg(run, "fusion", "shortcut", default=True)), _cfg(run, "loss", "lambda_nce")
            t2.setdefault((name, shortcut, nce), []).append(row)
    rank = lambda k: (not k[1], order.index(k[0]) if k[0] in order else 99, -(k[2] or 0))  # noqa: E731
    tables["table2_fusion"] = (["fusion mode", "f_T shortcut", "λ_nce", "mIoU", "MO-mIoU", *SPREAD_HEADER],
                               [[k[0], "yes" if k[1] else "no", "–" if k[2] is None else f"{k[2]:g}",
                                 *_over_seeds(t2[k])] for k in sorted(t2, key=rank)])  # fmt: skip
    # Table III: radius sets of the cross-correlation, short-term DF³, one row per (fusion, radii), at the λ_nce the
    # radius sweep ran with (its runs at non-default radii; the loss default if there are none): one thing varies.
    swept = [_cfg(run, "loss", "lambda_nce") for run in ok
             if _radii(run) is not None and _radii(run) != _default(_cfg(run, "fusion", "name"), "radii")]
    sweep_nce = max(set(swept), key=swept.count) if swept else _default_nce()
    t3: dict[tuple, list[Mapping]] = {}
    for run in ok:
        base, name, radii, row = _cfg(run, "fusion", "name"), _fusion_label(run), _radii(run), _row(run, "df3", "short")
        if (radii is not None and row and base in ("xcorr", "warp_xcorr")
                and bool(_cfg(run, "fusion", "shortcut", default=True)) == _default(base, "shortcut")
                and _cfg(run, "loss", "lambda_nce") in (None, sweep_nce)):
            t3.setdefault((name, radii), []).append(row)
    tables["table3_radius"] = (["fusion mode", "radius set", "mIoU", "MO-mIoU", *SPREAD_HEADER],
                               [[k[0], "r={" + ", ".join(map(str, k[1])) + "}", *_over_seeds(t3[k])]
                                for k in sorted(t3, key=lambda k: (not k[0].startswith("warp_xcorr"), k[0], len(k[1]),
                                                                   k[1]))])  # fmt: skip
    # The multi-task table, in DINO-Foresight's layout: per horizon, segmentation (mIoU, MO-mIoU), depth (δ1,
    # AbsRel), normals (mean angle, 11.25°), for the runs that read the forecast as depth or normals.
    formats = {"miou": "{:.1f}", "mo_miou": "{:.1f}", **{k: f for k, _, f in DENSE_COLUMNS}}  # AbsRel: 3 digits
    multi = []
    for run in ok:
        if not any(r.get(k) is not None for r in run["rows"] for k, _, _ in DENSE_COLUMNS):
            continue
        for method in ("oracle", "copy_last", "df3", "foresight"):
            s, m = _row(run, method, "short"), _row(run, method, "mid")
            if s or m:
                multi.append([METHOD_NAMES.get(method, method), _fusion_label(run),
                              *(None if (row or {}).get(k) is None else f.format(row[k])
                                for row in (s, m) for k, f in formats.items())])
    names = ["mIoU", "MO-mIoU", *(name for _, name, _ in DENSE_COLUMNS)]
    tables["multitask"] = (["method", "fusion", *(f"{h} {n}" for h in ("short", "mid") for n in names)], multi)
    return tables


def write_report(runs: Sequence[Mapping], out_dir: str | Path) -> str:
    """Markdown of every non-empty table (+ one CSV each) into ``out_dir``; returns the markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    parts = []
    for name, (header, body) in report_tables(runs).items():
        if not body:
            continue
        parts.append(f"## {name}\n\n{markdown_table(header, body)}\n")
        with open(out / f"{name}.csv", "w", newline="") as f:
            csv.writer(f).writerows([header, *body])
    failed = [r for r in runs if "error" in r]
    if failed:
        parts.append("## failed jobs\n\n" + "\n".join(f"- {r['path']}: {' '.join(r['error'])}" for r in failed) + "\n")
    text = "\n".join(parts) or "no results.json found\n"
    (out / "report.md").write_text(text)
    return text
