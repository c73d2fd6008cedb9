"""Text forms of the metrics: the fixed-width table the CLI prints and summary.md.

Numbers are in engineering notation with three significant digits (1.23e-05);
a metric that does not apply (no funnel, never settled) prints as "n/a".
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Optional, Sequence

# (metric key, column title, unit): the columns of every table, in order.
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("max_abs_e", "max|e|", "m"),
    ("mean_e", "mean e", "m"),
    ("mean_abs_e", "mean|e|", "m"),
    ("rms_e", "RMS e", "m"),
    ("std_e", "std e", "m"),
    ("max_abs_u", "max|u|", "V"),
    ("rms_u", "RMS u", "V"),
    ("funnel_violation_share", "|e|>=rho", "-"),
    ("settle_time_s", "settle", "s"),
    ("run_max_abs_e", "run max|e|", "m"),
)

_KEY_WIDTH = 4
_LABEL_WIDTH = 11
_NUMBER_WIDTH = 10
NOT_APPLICABLE = "n/a"


def format_value(value: Optional[float]) -> str:
    """A metric as text: 1.23e-05, or "n/a" for None."""
    if value is None:
        return NOT_APPLICABLE
    return f"{value:.2e}"


def format_ratio(value: Optional[float]) -> str:
    return NOT_APPLICABLE if value is None else f"{value:.3f}"


def _cells(key: str, metrics: Mapping) -> list[str]:
    cells = [format_value(metrics.get(k)) for k, _, _ in COLUMNS]
    cells.append("DIVERGED" if metrics.get("diverged") else "")
    return cells


def _widths(keys: Sequence[str], labels: Sequence[str]) -> tuple[int, int]:
    kw = max([_KEY_WIDTH, *(len(k) for k in keys)])
    lw = max([_LABEL_WIDTH, *(len(label) for label in labels)])
    return kw, lw


def table_header(keys: Sequence[str] = (), labels: Sequence[str] = ()) -> str:
    """The two header lines (titles, units) of the fixed-width table, and a rule."""
    kw, lw = _widths(keys, labels)
    titles = f"{'key':<{kw}} {'controller':<{lw}}" + "".join(f" {t:>{_NUMBER_WIDTH}}" for _, t, _ in COLUMNS)
    units = f"{'':<{kw}} {'':<{lw}}" + "".join(f" {'(' + u + ')':>{_NUMBER_WIDTH}}" for _, _, u in COLUMNS)
    return "\n".join([titles, units.rstrip(), "-" * len(titles)])


def table_row(key: str, label: str, metrics: Mapping, keys: Sequence[str] = (), labels: Sequence[str] = ()) -> str:
    """One controller's line of the fixed-width table (widths as table_header with the same keys, labels)."""
    kw, lw = _widths(keys, labels)
    cells = _cells(key, metrics)
    line = f"{key:<{kw}} {label:<{lw}}" + "".join(f" {c:>{_NUMBER_WIDTH}}" for c in cells[:-1])
    return (line + ("  " + cells[-1] if cells[-1] else "")).rstrip()


def format_table(controllers: Mapping[str, Mapping], title: Optional[str] = None) -> str:
    """The whole fixed-width table of one case.

    `controllers` maps a key ("C1") to its metrics dict with a "label", the
    shape of caseN.json's "controllers".
    """
    keys = list(controllers)
    labels = [str(m.get("label", "")) for m in controllers.values()]
    lines = [title] if title else []
    lines.append(window_line(controllers))
    lines.append(table_header(keys, labels))
    lines += [table_row(k, lab, controllers[k], keys, labels) for k, lab in zip(keys, labels)]
    return "\n".join(lines)


def window_line(controllers: Mapping[str, Mapping]) -> str:
    """What the columns cover: the metrics window (each run's, where the runs' differ: a diverged run's ends
    where it stopped) and the whole run."""
    spans = {(m.get("window_start_s"), m.get("window_end_s")) for m in controllers.values()}
    spans.discard((None, None))
    if not spans:
        where = "the metrics window"
    elif len(spans) == 1:
        (a, b), = spans
        where = f"the window [{a:g}, {b:g}) s"
    else:
        where = "each run's window (" + ", ".join(
            f"{k}: [{m['window_start_s']:g}, {m['window_end_s']:g}) s" for k, m in controllers.items()
            if m.get("window_start_s") is not None) + ")"
    return f"max|e| … RMS u over {where}; |e|>=rho, settle and run max|e| over the whole run"


def markdown_table(controllers: Mapping[str, Mapping]) -> str:
    """The same table as format_table, in GitHub markdown, under the line that says what it covers."""
    head = ["key", "controller"] + [f"{t} ({u})" for _, t, u in COLUMNS] + ["diverged"]
    lines = [window_line(controllers).replace("|", "\\|"), "",
             "| " + " | ".join(h.replace("|", "\\|") for h in head) + " |",
             "|" + "---|" * 2 + "---:|" * len(COLUMNS) + "---|"]
    for key, m in controllers.items():
        cells = [key, str(m.get("label", ""))] + [format_value(m.get(k)) for k, _, _ in COLUMNS]
        cells.append("yes" if m.get("diverged") else "no")
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


@dataclass
class Section:
    """One case (or scenario) of a summary: its table and the files written for it."""

    title: str
    controllers: Mapping[str, Mapping]
    description: str = ""  # printed under the title
    source: str = ""
    notes: Sequence[str] = ()
    figures: Sequence[str] = field(default_factory=list)  # file names, relative to the summary
    data_files: Sequence[str] = field(default_factory=list)
    published: Sequence[Mapping] = ()  # the paper's rows beside ours (ehservo.paper.comparison)


def published_table(rows: Sequence[Mapping]) -> str:
    """The paper's published rows beside ours, with the ratios, in GitHub markdown."""
    lines = ["| key | controller | max\\|e\\| paper (m) | ours | ratio | RMS e paper (m) | ours | ratio | "
             "Average μ paper (m) | our mean e |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['key']} | {r['label']} | {format_value(r['paper_max_abs_e'])} | "
                     f"{format_value(r['max_abs_e'])} | {format_ratio(r['max_ratio'])} | "
                     f"{format_value(r['paper_rms_e'])} | {format_value(r['rms_e'])} | {format_ratio(r['rms_ratio'])} | "
                     f"{format_value(r['paper_average'])} | {format_value(r['mean_e'])} |")
    return "\n".join(lines)


METRIC_NOTES = (
    "Metrics (ehservo.metrics): max|e|, mean e, mean|e|, RMS e, std e (population) and max|u|, RMS u "
    "over the last `metrics.window_s` of each run; e = x1 - x1d is the true error (not the measured one), "
    "u the controller's command before any valve saturation.",
    "|e|>=rho: over the whole run, the share of samples at which the controller's funnel rho(t) is "
    "defined and |e| >= rho; n/a for controllers without a funnel.",
    "settle: the time after which |e| stays below C1's rho_inf to the end of the run; n/a if it never does.",
    "run max|e|: the largest |e| of the whole run, the start's transient included (max|e| is the window's).",
    "Trace CSVs keep one row per k controller samples (k in their header comment), at most 20000 rows; "
    "figures are drawn from the full-rate traces.",
)


def summary_markdown(sections: Sequence[Section], title: str = "ehservo results") -> str:
    """summary.md text: one table per section, its figures and data files, then the metric definitions."""
    lines = [f"# {title}", ""]
    for s in sections:
        lines += [f"## {s.title}", ""]
        if s.description:
            lines += [s.description, ""]
        if s.source:
            lines += [f"Scenario: `{s.source}`", ""]
        lines += [markdown_table(s.controllers), ""]
        if s.published:
            lines += ["The paper's published rows (Tables 3-4) beside ours:", "", published_table(s.published), ""]
        lines += [f"- {n}" for n in s.notes]
        if s.notes:
            lines.append("")
        if s.data_files:
            lines += ["Data: " + ", ".join(f"[{f}]({f})" for f in s.data_files), ""]
        for f in s.figures:
            lines += [f"![{Path(f).stem}]({f})", ""]
    lines += ["## Definitions", ""] + [f"- {n}" for n in METRIC_NOTES] + [""]
    return "\n".join(lines)


def write_summary(out_dir: os.PathLike | str, sections: Sequence[Section], name: str = "summary.md",
                  title: str = "ehservo results") -> Path:
    """Writes out_dir/name (markdown, see summary_markdown) and returns its path."""
    path = Path(out_dir) / name
    path.write_text(summary_markdown(sections, title), encoding="utf-8")
    return path
