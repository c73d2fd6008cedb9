"""Scenarios run into files (``reproduce`` and ``simulate``): each job's table printed row by row, its JSON,
trace CSV and figures, and the summary, all staged and moved into place together."""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, TextIO

import numpy as np

import ehservo
from ehservo import figures, paper, report
from ehservo.cli.common import UsageError
from ehservo.staging import staged
from ehservo.metrics import METRIC_KEYS, RUN_KEYS
from ehservo.scenarios import toml_literal

MAX_CSV_ROWS = 20000
CSV_CHANNELS = (("x1_m", "x1_m"), ("e_m", "e_m"), ("u", "u"), ("rho_m", "rho_m"))
CSV_CHUNK_ROWS = 4096


@dataclass
class Job:
    """One scenario to run: what it is called in outputs and which controllers run."""

    config: Any
    stem: str  # output file prefix: "case1", or the scenario's name
    title: str  # figure and table title: "Case 1"
    keys: list
    case: Optional[int] = None
    overrides: dict = field(default_factory=dict)


def safe_stem(name: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return stem or "scenario"


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _json_override(value):
    """An override as JSON: itself, or its TOML text where JSON has no such value (nan, inf)."""
    if isinstance(value, float) and not math.isfinite(value):
        return toml_literal(value)
    if isinstance(value, list):
        return [_json_override(v) for v in value]
    return value


def controller_record(result) -> dict:
    """caseN.json's entry of one controller: its label, then the metrics (computed as the run went): the
    window's, the window itself, the whole run's."""
    record = {"label": result.label}
    record.update({k: _json_value(result.metrics[k]) for k in (*METRIC_KEYS, *RUN_KEYS)})
    return record


def write_traces_csv(path: Path, job: Job, results: dict) -> int:
    """Traces at most MAX_CSV_ROWS rows long: t, x1d once, then per controller x1, e, u, rho. Written chunk by
    chunk, so no table of the whole file is built in memory. Returns the controller samples per CSV row."""
    every = max(int(r.trace_every) for r in results.values())
    period = float(job.config.controller_period_s)

    def on_grid(r) -> np.ndarray:
        """The trace's rows at samples 0, N, 2N, …: the CSV has one time column, so a diverged run's last
        row, at the sample it diverged on, is left out when that sample is off the grid."""
        tr = np.asarray(r.trace)
        if r.diverged and round(r.diverged_at_s / period) % every:
            return tr[:-1]
        return tr

    traces = {key: on_grid(r) for key, r in results.items()}
    longest = max(traces.values(), key=len)
    rows = longest.shape[0]
    stride = max(1, math.ceil(rows / MAX_CSV_ROWS))
    names = ["t_s", "x1d_m"] + [f"{key}_{suffix}" for key in traces for _, suffix in CSV_CHANNELS]
    samples = stride * every
    header = [
        f"ehservo traces of {job.config.name} ({job.config.source})",
        f"decimated: one row per {samples} controller sample{'s' if samples > 1 else ''} "
        f"(h = {period:g} s, so a row every {samples * period:g} s); rows are picked, not averaged",
        "x1d_m desired position (m); per controller: x1_m position, e_m = x1 - x1d true error (m), "
        "u command, rho_m funnel (m; nan without a funnel); nan after a diverged run ends",
    ]
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write("".join(f"# {line}\n" for line in header))
        f.write(",".join(names) + "\n")
        for start in range(0, rows, stride * CSV_CHUNK_ROWS):
            idx = np.arange(start, min(rows, start + stride * CSV_CHUNK_ROWS), stride)
            columns = [figures.channel(longest, "t_s")[idx], figures.channel(longest, "x1d_m")[idx]]
            for tr in traces.values():
                have = idx < tr.shape[0]
                for channel, _ in CSV_CHANNELS:
                    col = np.full(idx.size, np.nan)
                    col[have] = figures.channel(tr, channel)[idx[have]]
                    columns.append(col)
            np.savetxt(f, np.column_stack(columns), delimiter=",", fmt="%.8g")
    return samples


def run_job(job: Job, staging: Path, out: TextIO) -> report.Section:
    """Runs every controller of `job`, printing its table row by row; writes its files into `staging`."""
    config = job.config
    labels = [config.label(k) for k in job.keys]
    heading = config.description if config.description.startswith(job.title) else f"{job.title}: {config.description}"
    out.write(f"\n{heading}\n  scenario {config.source}\n")
    if job.overrides:
        out.write("  overrides " + ", ".join(f"{k}={toml_literal(v)}" for k, v in job.overrides.items()) + "\n")
    out.write(report.table_header(job.keys, labels) + "\n")
    out.flush()
    results: dict = {}
    records: dict = {}
    for key, label in zip(job.keys, labels):
        result = ehservo.simulate(config, key)
        results[key] = result
        records[key] = controller_record(result)
        out.write(report.table_row(key, label, records[key], job.keys, labels) + "\n")
        out.flush()
    out.write(f"  {report.window_line(records)}\n")

    document: dict = {"case": job.case} if job.case is not None else {
        "scenario": config.name, "source": config.source,
        "overrides": {k: _json_override(v) for k, v in job.overrides.items()},
    }
    document["controllers"] = records
    json_name, csv_name = f"{job.stem}.json", f"{job.stem}_traces.csv"
    with open(staging / json_name, "w", encoding="utf-8") as f:
        json.dump(document, f, indent=2, allow_nan=False)
        f.write("\n")
    notes = []
    data_files, pngs = [json_name], []
    if any(r.trace_every for r in results.values()):
        stride = write_traces_csv(staging / csv_name, job, results)
        data_files.append(csv_name)
        out.write("  drawing figures ...")
        out.flush()
        started = time.perf_counter()
        pngs = figures.write_case_figures(config, results, staging, job.stem, job.title)
        out.write(f" {len(pngs)} in {time.perf_counter() - started:.1f} s\n")
        out.flush()
    else:
        notes.append("No trace kept (simulation.trace = false): the metrics come from every sample, as always; "
                     "there is no trace CSV and no figure.")
    diverged = [k for k, r in results.items() if r.diverged]
    for k in diverged:
        notes.append(f"{k} diverged at t = {results[k].diverged_at_s:g} s; its metrics use the samples up to "
                     "that one.")
    if job.overrides:
        notes.append("Overrides: " + ", ".join(f"`{k} = {toml_literal(v)}`" for k, v in job.overrides.items()))
    if len(data_files) > 1:
        notes.append(f"Trace CSV: one row per {stride} controller sample{'s' if stride > 1 else ''}.")
    published = []
    if job.case is not None:
        rows = [r for r in paper.published_rows(job.case) if r.key in records]
        published = paper.comparison(rows, [records[r.key] for r in rows])
        for r in published:
            out.write(f"  paper {r['key']} {r['label']}: max|e| {report.format_value(r['paper_max_abs_e'])} "
                      f"(ours / paper {report.format_ratio(r['max_ratio'])}), RMS e "
                      f"{report.format_value(r['paper_rms_e'])} ({report.format_ratio(r['rms_ratio'])})\n")
    return report.Section(title=job.title, controllers=records, description=config.description,
                          source=str(config.source), notes=notes, figures=[p.name for p in pngs],
                          data_files=data_files, published=published)


def run_jobs(jobs: Sequence[Job], out_dir: Path, summary_name: str, out: TextIO) -> list[Path]:
    """Runs the jobs into a staging directory, then moves every file into out_dir."""
    with staged(out_dir) as (staging, written):
        sections = [run_job(job, staging, out) for job in jobs]
        report.write_summary(staging, sections, name=summary_name)
    return written


def execute(jobs: Sequence[Job], out_dir: Path, summary_name: str, out: TextIO) -> int:
    """Checks first that every job's traces can be held (ehservo.trace_refusal), then runs them all; prints what
    it wrote and how long it took."""
    for job in jobs:  # a job's traces are all held until its figures are drawn
        why = ehservo.trace_refusal(job.config, len(job.keys))
        if why:
            raise UsageError(f"{job.config.source}: {why}")
    started = time.perf_counter()
    written = run_jobs(jobs, out_dir, summary_name, out)
    out.write(f"\nwrote {len(written)} files to {out_dir} in {time.perf_counter() - started:.1f} s\n")
    out.flush()
    return 0
