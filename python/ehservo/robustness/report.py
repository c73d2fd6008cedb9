"""What a Monte Carlo set's runs say: statistics per controller, the runs table (parquet), summary.md and the
figures.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

def _max_error(rows: Sequence[dict], key: str = "max_abs_e") -> np.ndarray:
    """max |e| of each run (over its metrics window; key run_max_abs_e: over the whole run), a diverged run's
    infinite."""
    return np.array([np.inf if r["diverged"] or r.get(key) is None else r[key] for r in rows])


def funnel_held_share(rows: Sequence[dict]) -> float | None:
    """The share of runs whose funnel held (|e| < ρ at every sample: funnel share 0, not diverged) among runs
    of a controller with a funnel; None for a controller without one."""
    with_funnel = [r for r in rows if r.get("funnel_share") is not None and math.isfinite(r["funnel_share"])]
    if not with_funnel:
        return None
    return float(np.mean([r["funnel_share"] == 0 and not r["diverged"] for r in with_funnel]))


def statistics(rows: Iterable[dict], controllers: Sequence[str]) -> list[dict]:
    """Per controller: median, 95th percentile and worst max |e| over its runs, that over the metrics window
    and that over the whole run (``run_…``) side by side (a diverged run counts as infinite), the window
    (``window_of``), the share of clean runs and the share whose funnel held."""
    out = []
    rows = list(rows)
    for key in controllers:
        mine = [r for r in rows if r["controller"] == key]
        e, run_e = _max_error(mine), _max_error(mine, "run_max_abs_e")
        out.append({"controller": key, "label": mine[0]["label"] if mine else key, "runs": len(mine),
                    "window": window_of(mine),
                    "median_max_abs_e": float(np.quantile(e, 0.5, method="inverted_cdf")) if mine else None,
                    "p95_max_abs_e": float(np.quantile(e, 0.95, method="inverted_cdf")) if mine else None,
                    "worst_max_abs_e": float(np.max(e)) if mine else None,
                    "run_median_max_abs_e": float(np.quantile(run_e, 0.5, method="inverted_cdf")) if mine else None,
                    "run_worst_max_abs_e": float(np.max(run_e)) if mine else None,
                    "clean_share": float(np.mean([r["clean"] for r in mine])) if mine else None,
                    "funnel_held_share": funnel_held_share(mine),
                    "diverged": int(sum(r["diverged"] for r in mine))})
    return out


def write_parquet(path: Path, rows: Sequence[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns: dict = {}
    for r in rows:
        for k in r:
            columns.setdefault(k, [])
    for k in columns:
        columns[k] = [r.get(k) for r in rows]
    pq.write_table(pa.table(columns), path)


def read_parquet(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def _cell(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, float) and math.isinf(x):
        return "diverged"
    return f"{x:.3g}"


def statistics_table(stats: Sequence[dict]) -> list[str]:
    """Markdown rows: median, p95 and worst max |e| over the metrics window, median and worst run max |e| (the
    whole run), the clean share of each controller."""
    lines = ["| controller | runs | median max \\|e\\| (m) | p95 max \\|e\\| (m) | worst max \\|e\\| (m) | "
             "run max \\|e\\|: median / worst (m) | clean | funnel held | diverged |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in stats:
        held = "—" if s.get("funnel_held_share") is None else f"{s['funnel_held_share']:.1%}"
        lines.append(f"| {s['controller']} ({s['label']}) | {s['runs']} | {_cell(s['median_max_abs_e'])} | "
                     f"{_cell(s['p95_max_abs_e'])} | {_cell(s['worst_max_abs_e'])} | "
                     f"{_cell(s['run_median_max_abs_e'])} / {_cell(s['run_worst_max_abs_e'])} | {s['clean_share']:.1%} | "
                     f"{held} | {s['diverged']} |")
    return lines


def summary_markdown(title: str, setup: Sequence[str], stats: Sequence[dict], figures: Sequence[str],
                     extra: Sequence[str] = ()) -> str:
    """The summary: the setup, the statistics table, the figures, then `extra` lines (the tail's tables)."""
    lines = [f"# {title}", "", *[f"- {line}" for line in setup], "",
             "max |e| over the metrics window of each run, run max |e| over the whole run (the initial error and the "
             "transient included); a diverged run counts as infinite in the percentiles. "
             "Clean: not diverged and |u| within the valve's ±saturation_v over the whole run. Funnel held: |e| < ρ at "
             "every sample of the run (controllers with a funnel).", "",
             *statistics_table(stats), ""]
    lines += [f"![{name}]({name})" for name in figures]
    lines += ["", *extra] if extra else []
    return "\n".join(lines) + "\n"


def window_of(rows: Sequence[dict]) -> str:
    """What max |e| covers, from the rows: one window, or the span of theirs (a diverged run's ends early)."""
    spans = {(r["window_start_s"], r["window_end_s"]) for r in rows
             if r.get("window_start_s") is not None and not r["diverged"]}
    diverged = " (a diverged run's up to where it stopped)" if any(r["diverged"] for r in rows) else ""
    if len(spans) == 1:
        (a, b), = spans
        return f"max |e| over the metrics window [{a:g}, {b:g}) s of each run{diverged}; run max |e| over the whole run"
    return f"max |e| over each run's metrics window{diverged}; run max |e| over the whole run"


def drawn_keys(rows: Sequence[dict]) -> list[str]:
    """The columns of the drawn values (and θ, theta.theta1 …): dotted keys with more than one value among the rows (a noise seed is
    drawn too, but is no parameter)."""
    keys = [k for k in (rows[0] if rows else {}) if "." in k and not k.endswith(".seed")]
    return [k for k in keys if isinstance(rows[0][k], (int, float)) and not isinstance(rows[0][k], bool)
            and len({r[k] for r in rows}) > 1]


def distribution_figure(rows: Sequence[dict], controllers: Sequence[str], path: Path, title: str) -> Path:
    """The distribution of max |e| of each controller: its empirical CDF on a log axis, p95 marked; diverged
    runs are the part of the curve that never reaches 1."""
    from ehservo.figures import new_figure, save_figure

    fig, axes = new_figure()
    ax = axes[0, 0]
    for key in controllers:
        mine = [r for r in rows if r["controller"] == key]
        e = np.sort(_max_error(mine))
        finite = e[np.isfinite(e)]
        if not finite.size:
            ax.plot([], [], label=f"{key} ({mine[0]['label']}): every run diverged")
            continue
        share = np.arange(1, finite.size + 1) / e.size
        (line,) = ax.step(finite, share, where="post", label=f"{key} ({mine[0]['label']})")
        p95 = np.quantile(e, 0.95, method="inverted_cdf")
        if np.isfinite(p95):
            ax.axvline(p95, color=line.get_color(), linestyle=":", linewidth=1.0)
    ax.set_xscale("log")
    ax.set_xlabel(r"max $|e|$ over the metrics window (m); dotted: 95th percentile")
    ax.set_ylabel("share of plants")
    ax.set_ylim(0, 1.02)
    ax.grid(True, linewidth=0.4, alpha=0.6)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(title)
    return save_figure(fig, path)


def worst_figure(rows: Sequence[dict], key: str, path: Path, title: str, worst_share: float = 0.05) -> Path:
    """max |e| of controller `key` against each drawn value, the worst `worst_share` of the plants in red:
    which parameters made them worst."""
    from ehservo.figures import new_figure, save_figure

    mine = [r for r in rows if r["controller"] == key]
    keys = drawn_keys(mine)
    cols = 3
    n = max(1, len(keys))
    fig, axes = new_figure(rows=math.ceil(n / cols), cols=cols, height=2.4, width=9.0)
    e = _max_error(mine)
    shown = np.where(np.isfinite(e), e, np.nan)
    ceiling = np.nanmax(shown) * 3 if np.isfinite(shown).any() else 1.0
    shown = np.where(np.isfinite(e), e, ceiling)  # diverged runs on a line above the rest
    cut = np.quantile(e, 1 - worst_share, method="inverted_cdf") if e.size else np.inf
    worst = e >= cut
    for ax, k in zip(axes.flat, keys):
        x = np.array([r[k] for r in mine], dtype=float)
        ax.scatter(x[~worst], shown[~worst], s=4, color="0.6", linewidths=0)
        ax.scatter(x[worst], shown[worst], s=8, color="tab:red", linewidths=0)
        ax.set_yscale("log")
        ax.set_xlabel(k.split(".", 1)[1] if "." in k else k, fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(True, linewidth=0.4, alpha=0.6)
    for ax in list(axes.flat)[len(keys):]:
        ax.set_visible(False)
    fig.suptitle(f"{title}: max |e| of {key} ({mine[0]['label'] if mine else key}) against each drawn value; "
                 f"red: the worst {100 * worst_share:g} %" + ("; top line: diverged" if (~np.isfinite(e)).any() else ""),
                 fontsize=9)
    return save_figure(fig, path)
