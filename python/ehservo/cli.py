"""The ``ehservo`` command line: reproduce the paper's cases, or simulate any scenario.

    ehservo reproduce --case {1,2,3,all} --out DIR
    ehservo simulate CONFIG.toml [--controller KEY ...] [--set key=value ...] [--trace-every N | --no-trace] --out DIR
    ehservo study --out DIR [--plants N] [--workers K | --scheduler ADDRESS]
    ehservo montecarlo SCENARIO --samples N [--seed S] [--vary ...] [--controller KEY ...] --out DIR
    ehservo tune SCENARIO --controller KEY --period S [--delay D] --trials N [--storage sqlite:///F.db] --out DIR

Every input is checked before anything runs. Outputs are written into a
staging directory inside DIR and moved into place only when all of them are
complete, so a failed or interrupted run leaves no partial files. Exit codes:
0 done, 2 bad input (one line on stderr naming what is wrong; a scenario file
that fails validation lists every problem), 1 an unexpected failure while
running.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, TextIO

import numpy as np

import ehservo
from ehservo import figures, paper, report
from ehservo.metrics import METRIC_KEYS
from ehservo.scenarios import CASES, toml_literal

try:  # Python >= 3.11
    import tomllib as _toml
except ModuleNotFoundError:  # pragma: no cover - older Pythons with tomli installed
    try:
        import tomli as _toml  # type: ignore[no-redef]
    except ModuleNotFoundError:
        _toml = None  # type: ignore[assignment]

PROG = "ehservo"
MAX_CSV_ROWS = 20000
MAX_SAMPLES = 10_000_000  # plants of one Monte Carlo set: a million chunks of tasks at most
CSV_CHANNELS = (("x1_m", "x1_m"), ("e_m", "e_m"), ("u", "u"), ("rho_m", "rho_m"))


class UsageError(Exception):
    """Bad command-line input: reported as one line on stderr, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument as one line instead of usage + error."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


# -- input -------------------------------------------------------------------


def parse_set(items: Sequence[str]) -> dict:
    """`--set key=value` items as {dotted_key: value}, values parsed as TOML values."""
    overrides: dict = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or not text.strip():
            raise UsageError(f"bad --set '{item}': expected key=value, e.g. --set simulation.duration_s=6.0")
        if not re.fullmatch(r"[A-Za-z0-9_\-]+(\.[A-Za-z0-9_\-]+)*", key):
            raise UsageError(f"bad --set '{item}': '{key}' is not a dotted key like controllers.C1.k1")
        if _toml is None:  # pragma: no cover
            raise UsageError("--set needs Python >= 3.11 (tomllib) or the tomli package")
        try:
            parsed = _toml.loads("v = " + text)
        except _toml.TOMLDecodeError as exc:
            raise UsageError(
                f"bad --set '{item}': '{text}' is not a TOML value ({exc}); strings need quotes: key='\"text\"'"
            ) from None
        if set(parsed) != {"v"}:
            raise UsageError(f"bad --set '{item}': '{text}' is more than one TOML value")
        value = parsed["v"]
        try:
            toml_literal(value)
        except TypeError:
            raise UsageError(
                f"bad --set '{item}': a {type(value).__name__} cannot override a scenario value "
                "(use a number, boolean, string or list)"
            ) from None
        overrides[key] = value
    return overrides


def _load(source, overrides: Optional[dict] = None):
    return ehservo.load_case(source, overrides or None)


def _check_out_dir(out: str) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    return path


def _check_controllers(config, requested: Optional[Sequence[str]]) -> list[str]:
    keys = list(config.controller_keys)
    if not requested:
        return keys
    chosen: list[str] = []
    for key in requested:
        if key not in keys:
            raise UsageError(f"no controller '{key}' in {config.source} (it has {', '.join(keys)})")
        if key not in chosen:
            chosen.append(key)
    return chosen


# -- one scenario's run --------------------------------------------------------


@dataclass
class Job:
    """One scenario to run: what it is called in outputs and which controllers run."""

    config: Any
    stem: str  # output file prefix: "case1", or the scenario's name
    title: str  # figure and table title: "Case 1"
    keys: list
    case: Optional[int] = None
    overrides: dict = field(default_factory=dict)


def _safe_stem(name: str) -> str:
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
    """caseN.json's entry of one controller: its label, then the metrics (computed as the run went)."""
    record = {"label": result.label}
    record.update({k: _json_value(result.metrics[k]) for k in METRIC_KEYS})
    return record


CSV_CHUNK_ROWS = 4096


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
    with _staged(out_dir) as (staging, written):
        sections = [run_job(job, staging, out) for job in jobs]
        report.write_summary(staging, sections, name=summary_name)
    return written


# -- commands ------------------------------------------------------------------


def _variant(path: Optional[str]):
    """The --variant file, or None."""
    from ehservo.variants import VariantError, load_variant

    if path is None:
        return None
    try:
        return load_variant(path)
    except VariantError as exc:
        raise UsageError(f"--variant: {exc}") from None


def _variant_overrides(variant, scenario: str, known: Optional[Sequence[str]] = None) -> dict:
    """What the variant sets in `scenario`; a variant that sets nothing there, or (for the paper's cases) names
    a scope that is neither [all] nor a case, is refused: a misspelt [Case2] must not pass as applied."""
    from ehservo.variants import ALL

    if variant is None:
        return {}
    unknown = [s for s in variant.scopes if known is not None and s != ALL and s not in known]
    if unknown:
        raise UsageError(f"--variant {variant.source}: [{unknown[0]}] is neither [all] nor a scenario name "
                         f"({', '.join(known)})")
    overrides = variant.overrides_for(scenario)
    if not overrides:
        raise UsageError(f"--variant {variant.source}: names nothing for scenario '{scenario}' (its tables: "
                         f"{', '.join(f'[{s}]' for s in variant.scopes)})")
    return overrides


def trace_overrides(args) -> dict:
    """--trace-every N / --no-trace as overrides of the scenario's [simulation] table."""
    if args.no_trace:
        return {"simulation.trace": False}
    if args.trace_every is not None:
        if args.trace_every < 1:
            raise UsageError(f"--trace-every {args.trace_every}: must be at least 1 (--no-trace keeps no trace)")
        return {"simulation.trace": True, "simulation.trace_every": args.trace_every}
    return {}


def cmd_reproduce(args, out: TextIO) -> int:
    out_dir = _check_out_dir(args.out)
    variant = _variant(args.variant)
    cases = list(CASES) if args.case == "all" else [int(args.case)]
    jobs = []
    for n in cases:
        config = _load(n)
        overrides = _variant_overrides(variant, config.name, [f"case{c}" for c in CASES])
        overrides.update(trace_overrides(args))
        if overrides:
            config = _load(n, overrides)
        title = f"Case {n}" + (f", variant {variant.name}" if variant else "")
        jobs.append(Job(config=config, stem=f"case{n}", title=title, keys=list(config.controller_keys), case=n,
                        overrides=overrides))
    return _execute(jobs, out_dir, "summary.md", out)


def cmd_simulate(args, out: TextIO) -> int:
    set_overrides = parse_set(args.set)
    variant = _variant(args.variant)
    out_dir = _check_out_dir(args.out)
    path = Path(args.config)
    if not path.exists():
        raise UsageError(f"scenario file not found: {args.config}")
    if not path.is_file():
        raise UsageError(f"scenario path is not a file: {args.config}")
    overrides = _variant_overrides(variant, _load(path).name)
    overrides.update(set_overrides)  # --set wins over the variant
    overrides.update(trace_overrides(args))  # and the trace options over both
    config = _load(path, overrides)
    keys = _check_controllers(config, args.controller)
    stem = _safe_stem(config.name)
    job = Job(config=config, stem=stem, title=config.name, keys=keys, overrides=overrides)
    return _execute([job], out_dir, f"{stem}_summary.md", out)


def cmd_study(args, out: TextIO) -> int:
    from ehservo import study
    from ehservo.cluster import ClusterError, dask_client

    out_dir = _check_out_dir(args.out)
    if args.plants < 0:
        raise UsageError(f"--plants must be >= 0, got {args.plants}")
    workers = _cluster_options(args.workers)
    started = time.perf_counter()
    if args.plants == 0:  # no robustness study: no cluster
        study.run_all(out_dir, out)
    else:
        try:
            with dask_client(workers, args.scheduler) as client:
                study.run_all(out_dir, out, client, args.plants)
        except ClusterError as exc:
            raise UsageError(str(exc)) from None
    out.write(f"wrote {out_dir / 'study.md'} and study.json in {time.perf_counter() - started:.1f} s\n")
    return 0


def cmd_calibrate(args, out: TextIO) -> int:
    from ehservo import calibration
    from ehservo.cluster import ClusterError, dask_client

    out_dir = _check_out_dir(args.out)
    args.workers = _cluster_options(args.workers)
    for flag, value in (("--generations", args.generations), ("--population", args.population)):
        if value < 1:
            raise UsageError(f"{flag} must be >= 1, got {value}")
    started = time.perf_counter()
    where = args.scheduler or f"a LocalCluster of {args.workers} workers"
    out.write(f"calibrating {len(calibration.FITTED)} open choices and PPRC's θ̂ on "
              f"{len(calibration.PUBLISHED)} published rows, on {where}\n")
    out.flush()

    def progress(evaluations: int, best: float) -> None:
        out.write(f"  {evaluations} evaluations, best objective {best:.4g}, {time.perf_counter() - started:.0f} s\n")
        out.flush()

    try:
        with dask_client(args.workers, args.scheduler) as client:
            cal = calibration.calibrate(seed=args.seed, generations=args.generations, population=args.population,
                                        client=client, progress=progress)
    except ClusterError as exc:
        raise UsageError(str(exc)) from None
    calibration.print_summary(cal, out)
    written = calibration.write(cal, out_dir)
    out.write(f"wrote {', '.join(p.name for p in written)} to {out_dir} in {time.perf_counter() - started:.0f} s\n")
    return 0


def _shown(path: Path) -> str:
    """A shipped scenario as firmware_config/…, wherever the package is installed; any other file as given."""
    from ehservo.scenarios import config_root

    try:
        return str(Path("firmware_config") / Path(path).resolve().relative_to(config_root().resolve()))
    except ValueError:
        return str(path)


def _scenario_file(text: str) -> Path:
    """SCENARIO: a case number of the paper (1, 2, 3) or a scenario file."""
    path = ehservo.case_path(int(text)) if text in {str(c) for c in CASES} else Path(text)
    if not path.is_file():
        raise UsageError(f"scenario file not found: {text}" if not path.exists() else f"not a file: {text}")
    return path


def _cluster_options(workers: Optional[int]) -> int:
    workers = 2 if workers is None else workers
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    return workers


def _plant_set(args, path: Path, overrides: dict):
    """The Monte Carlo set of --vary, --margin and --seed on the scenario, checked before any run."""
    from ehservo.robustness.plants import DEFAULT_VARY, MonteCarloError, PlantSet, check_plant_set

    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    vary = tuple(v.strip() for v in args.vary.split(",") if v.strip()) if args.vary is not None else DEFAULT_VARY
    if args.vary is not None and not vary:
        raise UsageError("--vary: names no quantity")
    plants = PlantSet.of_scenario(path, overrides, vary=vary, margin=args.margin, seed=args.seed)
    try:
        return plants, check_plant_set(plants)
    except MonteCarloError as exc:
        raise UsageError(str(exc)) from None


@contextlib.contextmanager
def _staged(out_dir: Path):
    """Yields (staging, written): a staging directory inside out_dir, whose files move into out_dir only if the
    block completes, and the list that then holds the moved files. A failure leaves out_dir as it was."""
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".ehservo-staging-", dir=out_dir))
    written: list[Path] = []
    try:
        yield staging, written
        for f in sorted(staging.iterdir()):
            target = out_dir / f.name
            os.replace(f, target)
            written.append(target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def cmd_montecarlo(args, out: TextIO) -> int:
    from ehservo.cluster import ClusterError, dask_client
    from ehservo.robustness import report as mc_report
    from ehservo.robustness.runner import run_plants

    if not 1 <= args.samples <= MAX_SAMPLES:
        raise UsageError(f"--samples must lie in [1, {MAX_SAMPLES:,}], got {args.samples}")
    if not 1 <= args.threads <= 256:
        raise UsageError(f"--threads must lie in [1, 256], got {args.threads}")
    workers = _cluster_options(args.workers)
    path = _scenario_file(args.scenario)
    out_dir = _check_out_dir(args.out)
    plants, base = _plant_set(args, path, parse_set(args.set))
    keys = _check_controllers(base, args.controller)
    where = args.scheduler or f"a LocalCluster of {workers} workers"
    out.write(f"{args.samples} plants × {len(keys)} controllers ({', '.join(keys)}) of {path}, drawn: "
              f"{', '.join(plants.vary)} (margin {plants.margin:g}, seed {plants.seed}), on {where}\n")
    out.flush()
    started = time.perf_counter()
    try:
        with dask_client(workers, args.scheduler) as client:
            rows = run_plants(client, plants, args.samples, keys, threads=args.threads, progress=sys.stderr)
    except ClusterError as exc:
        raise UsageError(str(exc)) from None
    elapsed = time.perf_counter() - started
    stats = mc_report.statistics(rows, keys)
    out.write("\n".join(mc_report.statistics_table(stats)) + "\n")
    with _staged(out_dir) as (staging, written):
        mc_report.write_parquet(staging / "runs.parquet", rows)
        title = f"Monte Carlo: {base.name}, {args.samples} plants"
        pngs = [mc_report.distribution_figure(rows, keys, staging / "max_error.png", title).name]
        pngs += [mc_report.worst_figure(rows, k, staging / f"worst_{k}.png", title).name for k in keys]
        setup = [f"scenario `{_shown(path)}`" + (f", overrides {', '.join(f'`{k} = {toml_literal(v)}`' for k, v in plants.overrides)}"
                                        if plants.overrides else ""),
                 f"{args.samples} plants, seed {plants.seed}, drawn: {', '.join(plants.vary)}, margin "
                 f"{plants.margin:g} (distributions: `ehservo.robustness.plants`)",
                 f"{len(rows)} runs in {elapsed:.1f} s on {where} ({len(rows) / elapsed:.0f} runs/s)",
                 "every run: `runs.parquet`, one row per (sample, controller)"]
        (staging / "summary.md").write_text(mc_report.summary_markdown(title, setup, stats, pngs), encoding="utf-8")
    out.write(f"wrote {len(written)} files to {out_dir} in {time.perf_counter() - started:.1f} s\n")
    return 0


def cmd_tune(args, out: TextIO) -> int:
    import dataclasses

    from ehservo.cluster import ClusterError, dask_client
    from ehservo.robustness import tuning
    from ehservo.scenarios import loop_overrides, toml_document

    for flag, value in (("--trials", args.trials), ("--plants", args.plants)):
        if value < 1:
            raise UsageError(f"{flag} must be >= 1, got {value}")
    if not args.period > 0:
        raise UsageError(f"--period must be > 0 s, got {args.period}")
    if args.delay < 0:
        raise UsageError(f"--delay must be >= 0 periods, got {args.delay}")
    if not 0 <= args.max_saturated <= 1:
        raise UsageError(f"--max-saturated must lie in [0, 1], got {args.max_saturated}")
    if args.storage is not None:
        if not args.storage.startswith("sqlite:///"):
            raise UsageError(f"--storage {args.storage}: expected sqlite:///FILE.db")
        folder = Path(args.storage[len("sqlite:///"):]).parent
        if not folder.is_dir():
            raise UsageError(f"--storage {args.storage}: folder {folder} does not exist")
    workers = _cluster_options(args.workers)
    path = _scenario_file(args.scenario)
    out_dir = _check_out_dir(args.out)
    file_overrides = parse_set(args.set)
    try:
        base = _load(path, file_overrides)
        loop = loop_overrides(base, args.period, args.delay)
        _load(path, {**file_overrides, **loop})
    except ehservo.ConfigError as exc:
        raise UsageError(f"--period {args.period:g} --delay {args.delay}: {exc}") from None
    plants, base = _plant_set(args, path, {**file_overrides, **loop})
    key = _check_controllers(base, [args.controller])[0]
    try:
        tuning.search_space(base.to_dict()["controllers"][key], args.period)
    except tuning.TuningError as exc:
        raise UsageError(f"--controller {key}: {exc}") from None
    where = args.scheduler or f"a LocalCluster of {workers} workers"
    out.write(f"tuning {key} ({base.label(key)}) of {path} at {args.period:g} s with {args.delay} period(s) of "
              f"delay: {args.trials} trials of {args.plants} plants (seed {plants.seed}), on {where}\n")
    out.flush()
    started = time.perf_counter()

    def progress(number: int, value: float, best: float) -> None:
        out.write(f"  trial {number}: {value:.4g} (best {best:.4g}), {time.perf_counter() - started:.0f} s\n")
        out.flush()

    try:
        with dask_client(workers, args.scheduler) as client:
            result = tuning.tune(client, plants, args.plants, key, args.trials, args.seed,
                                 max_saturated_share=args.max_saturated, storage=args.storage,
                                 study_name=args.study_name, progress=progress)
    except (ClusterError, tuning.TuningError) as exc:
        raise UsageError(str(exc)) from None
    tuned = ehservo.load_case_text(plants.text, plants.name, {**dict(plants.overrides), **result.overrides})
    header = (f"{base.name} with {key}'s gains tuned by `ehservo tune` (ehservo {ehservo.__version__}): "
              f"{args.trials} trials, {args.plants} plants of seed {plants.seed}, margin {plants.margin:g}, "
              f"drawn {', '.join(plants.vary)}; period {args.period:g} s, delay {args.delay}. Objective "
              f"{result.start_value:.4g} with the file's gains, {result.best_value:.4g} tuned.\n"
              f"Source: {_shown(path)}"
              + ("".join(f"\nOverride: {k} = {toml_literal(v)}" for k, v in file_overrides.items())))
    with _staged(out_dir) as (staging, written):
        (staging / "tuned.toml").write_text(toml_document(tuned.to_dict(), header), encoding="utf-8")
        tuning.write_trials_csv(staging / "trials.csv", result)
        tuning.write_plots(staging, result)
        setup = [f"scenario `{_shown(path)}`, controller {key} ({base.label(key)}), period {args.period:g} s, delay "
                 f"{args.delay}", f"{args.plants} plants, seed {plants.seed}, drawn: {', '.join(plants.vary)}, "
                 f"margin {plants.margin:g}", f"{len(result.trials)} trials (TPE, seed {args.seed}) in "
                 f"{time.perf_counter() - started:.0f} s on {where}",
                 "`tuned.toml`: the scenario with the tuned gains; `trials.csv`: every trial"]
        (staging / "summary.md").write_text(tuning.summary_markdown(f"Tuning {key} of {base.name}", setup, result),
                                            encoding="utf-8")
    if result.best_value >= result.start_value:
        out.write("no trial beat the scenario's own gains: keep the file's\n")
    out.write(f"objective {result.start_value:.4g} with the file's gains, {result.best_value:.4g} tuned; wrote "
              f"{', '.join(p.name for p in written)} to {out_dir}\n")
    return 0


def cmd_rig(args, out: TextIO) -> int:
    from ehservo import rig

    try:
        return rig.run_cli(config=args.config, channel=args.can, interface=args.interface, duration_s=args.duration,
                           log=args.log, faults=args.fault, out=out)
    except rig.RigError as exc:
        raise UsageError(str(exc)) from None


def _execute(jobs: Sequence[Job], out_dir: Path, summary_name: str, out: TextIO) -> int:
    for job in jobs:  # a job's traces are all held until its figures are drawn
        why = ehservo.trace_refusal(job.config, len(job.keys))
        if why:
            raise UsageError(f"{job.config.source}: {why}")
    started = time.perf_counter()
    written = run_jobs(jobs, out_dir, summary_name, out)
    out.write(f"\nwrote {len(written)} files to {out_dir} in {time.perf_counter() - started:.1f} s\n")
    out.flush()
    return 0


def _trace_options(parser: argparse.ArgumentParser) -> None:
    trace = parser.add_mutually_exclusive_group()
    trace.add_argument("--trace-every", type=int, metavar="N", help="keep one trace row per N controller samples "
                       "(simulation.trace_every); figures and the CSV say so; the metrics always use every sample")
    trace.add_argument("--no-trace", action="store_true", help="keep no trace (simulation.trace = false): metrics "
                       "only, no CSV and no figure; memory then does not grow with the duration")


def _cluster_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="LocalCluster worker processes (default 2)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://host:8786")


def _plant_set_arguments(parser: argparse.ArgumentParser, seed_help: str) -> None:
    """--seed, --vary, --margin and --set: the Monte Carlo set of plants (ehservo.robustness.plants)."""
    parser.add_argument("--seed", type=int, default=1, help=seed_help)
    parser.add_argument("--vary", metavar="NAMES", help="comma-separated quantities to draw (default: friction, "
                        "bulk_modulus, leakage, valve_gain, spool, noise, disturbance; also mass, period, delay)")
    parser.add_argument("--margin", type=float, default=0.1, help="widen every interval by this share of its width "
                        "on each side (default 0.1)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario value first (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    from ehservo.rig.faults import FAULT_SPEC_HELP  # here: python-can and canopen only once a parser is built

    parser = _Parser(prog=PROG, description="Position control of a valve-controlled asymmetric hydraulic cylinder: "
                     "simulations, metrics, tables and figures.")
    parser.add_argument("--version", action="version", version=f"{PROG} {ehservo.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    rep = sub.add_parser("reproduce", help="run the paper's cases and write tables, traces and figures",
                         description="Runs every controller of the shipped Case 1-3 scenarios and writes "
                         "DIR/caseN.json, DIR/caseN_traces.csv, DIR/caseN_*.png and DIR/summary.md.")
    rep.add_argument("--case", required=True, choices=[str(c) for c in CASES] + ["all"],
                     help="which case of the paper (or all)")
    rep.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    rep.add_argument("--variant", metavar="FILE", help="apply a named variant on top of each case, e.g. "
                     "firmware_config/cases/variants/first_profile.toml (see ehservo.variants)")
    _trace_options(rep)
    rep.set_defaults(func=cmd_reproduce)

    sim = sub.add_parser("simulate", help="run any scenario file",
                         description="Runs a scenario file and writes DIR/<name>.json, DIR/<name>_traces.csv, "
                         "DIR/<name>_*.png and DIR/<name>_summary.md, <name> being the scenario's name.")
    sim.add_argument("config", metavar="CONFIG.toml", help="scenario file (see firmware_config/cases/)")
    sim.add_argument("--controller", action="append", metavar="KEY",
                     help="controller key to run, e.g. C1 (repeatable; default: all of the file)")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a value before validation, e.g. --set controllers.C1.k1=20.0 "
                     "(TOML value syntax; repeatable)")
    sim.add_argument("--variant", metavar="FILE", help="apply a named variant first (--set wins over it)")
    sim.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    _trace_options(sim)
    sim.set_defaults(func=cmd_simulate)

    stu = sub.add_parser("study", help="the studies beyond the paper (funnel, networks, θ̂(0), period margin, "
                         "robustness over many plants)",
                         description="Writes DIR/study.json and DIR/study.md: the funnel-violation share of both "
                         "error transformations, what the networks add over PPARC, the effect of projecting "
                         "θ̂(0), and the largest clean controller period of every controller.")
    stu.add_argument("--plants", type=int, default=1000, metavar="N",
                     help="plants of the robustness study (default 1000; 0 skips it and its Dask cluster)")
    _cluster_arguments(stu)
    stu.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    stu.set_defaults(func=cmd_study)

    cal = sub.add_parser("calibrate", help="fit the choices the paper leaves open to its published ablation rows",
                         description="Fits σ1, the unmodelled f1 and f2 and PPRC's reading of θ̂ (one set for "
                         "every case; σ2 and Case 1's x1(0) held and reported over their ranges) to max |e| and "
                         "RMS e of PPARC and PPRC in Tables 3 and 4, by differential evolution on Dask; writes DIR/calibration.json, DIR/calibration.md (values, "
                         "residuals, readings, sensitivity) and DIR/paper_profile.toml (a variant file).")
    cal.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    cal.add_argument("--seed", type=int, default=1, help="the optimiser's seed (default 1)")
    cal.add_argument("--generations", type=int, default=25, help="differential evolution generations (default 25)")
    cal.add_argument("--population", type=int, default=6,
                     help="members per generation per dimension (default 6: 30 members, the 4 fitted choices and PPRC's θ̂)")
    _cluster_arguments(cal)
    cal.set_defaults(func=cmd_calibrate)

    mc = sub.add_parser("montecarlo", help="every controller on many plants drawn from the uncertainty box, on Dask",
                        description="Draws N plants (θ's physical parameters over Table 2's box and a margin beyond, "
                        "spool bandwidth, sensor noise, disturbances; see ehservo.robustness.plants), runs every "
                        "controller named on each in C++ batches on Dask, and writes DIR/runs.parquet (one row per "
                        "sample and controller), DIR/summary.md and DIR/max_error.png, DIR/worst_<KEY>.png.")
    mc.add_argument("scenario", metavar="SCENARIO", help="a case number (1, 2, 3) or a scenario file")
    mc.add_argument("--samples", type=int, required=True, metavar="N", help="plants to draw")
    _plant_set_arguments(mc, "sample i depends on (seed, i) alone (default 1)")
    mc.add_argument("--controller", action="append", metavar="KEY", help="controller to run (repeatable; default: all)")
    mc.add_argument("--threads", type=int, default=1, help="threads of the C++ batch runner per Dask task (default 1)")
    _cluster_arguments(mc)
    mc.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    mc.set_defaults(func=cmd_montecarlo)

    tu = sub.add_parser("tune", help="a controller's gains by Optuna over a fixed Monte Carlo set of plants",
                        description="Searches one controller's gains (TPE, seeded; ranges in "
                        "ehservo.robustness.tuning) for the least 95th-percentile max |e| over a fixed set of "
                        "plants at the period and delay given, trials on Dask; writes DIR/tuned.toml (the scenario "
                        "with the tuned gains), DIR/trials.csv, DIR/history.png, DIR/importance.png, DIR/summary.md.")
    tu.add_argument("scenario", metavar="SCENARIO", help="a case number (1, 2, 3) or a scenario file")
    tu.add_argument("--controller", required=True, metavar="KEY", help="the controller to tune, e.g. C1 or PID")
    tu.add_argument("--period", type=float, required=True, metavar="S", help="controller period, e.g. 1e-3")
    tu.add_argument("--delay", type=int, default=0, metavar="PERIODS", help="input delay in periods (default 0)")
    tu.add_argument("--trials", type=int, required=True, metavar="N", help="trials (a resumed study counts its own)")
    tu.add_argument("--plants", type=int, default=64, metavar="N", help="plants of the fixed set (default 64)")
    _plant_set_arguments(tu, "seed of the sampler and of the plants (default 1)")
    tu.add_argument("--max-saturated", type=float, default=0.01, metavar="SHARE",
                    help="share of samples |u| may spend at the valve's rated input before a run is penalised "
                    "(default 0.01)")
    tu.add_argument("--storage", metavar="URL", help="Optuna storage to resume from, e.g. sqlite:///study.db")
    tu.add_argument("--study-name", metavar="NAME", help="the study's name in the storage (default: scenario-KEY)")
    _cluster_arguments(tu)
    tu.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    tu.set_defaults(func=cmd_tune)

    rg = sub.add_parser("rig", help="the simulated test rig on a CAN bus (valve, position sensor, two pressure "
                        "transducers and the cylinder), in lock-step with the controller's SYNC",
                        description="Runs the CANopen devices of a rig file (built from the EDS files beside it) "
                        "and the plant of its scenario on a CAN interface, one plant period per SYNC, until "
                        "--duration of rig time has passed or SIGINT/SIGTERM. Fault SPECs: " + FAULT_SPEC_HELP
                        + ". power-on keeps the device switched off until T; bus-off, error-passive and bus-error "
                        "work on the virtual interface only.")
    rg.add_argument("--config", required=True, metavar="FILE", help="rig file, e.g. firmware_config/rig/rig.toml")
    rg.add_argument("--can", metavar="IFACE", help="CAN channel, e.g. vcan0 (default: the rig file's can_interface)")
    rg.add_argument("--interface", default="socketcan", choices=["socketcan", "virtual"],
                    help="python-can interface (default: socketcan)")
    rg.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of rig time (default: run "
                    "until SIGINT/SIGTERM)")
    rg.add_argument("--log", metavar="FILE", help="bus log, .asc or .blf (stamped with rig time)")
    rg.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="inject a fault at a rig time, e.g. drop-heartbeat:valve@2.0, freeze:position_sensor@3.0, "
                    "garbage@1.0, valve-fault@4.0 (repeatable)")
    rg.set_defaults(func=cmd_rig)
    return parser


def _print_config_error(exc: BaseException, err: TextIO) -> None:
    issues = list(getattr(exc, "issues", []) or [])
    if not issues:
        err.write(f"{PROG}: error: {exc}\n")
        return
    err.write(f"{PROG}: error: the scenario has {len(issues)} problem{'s' if len(issues) != 1 else ''}:\n")
    for file, key, message in issues:
        err.write(f"  {file}: {key}: {message}\n")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``ehservo`` script and ``python -m ehservo``; returns the exit code."""
    out, err = sys.stdout, sys.stderr
    try:
        args = build_parser().parse_args(argv)
        return args.func(args, out)
    except UsageError as exc:
        err.write(f"{PROG}: error: {exc}\n")
        return 2
    except ehservo.ConfigError as exc:
        _print_config_error(exc, err)
        return 2
    except KeyboardInterrupt:
        err.write(f"{PROG}: interrupted; nothing was written\n")
        return 130
    except OSError as exc:
        err.write(f"{PROG}: error: {exc}\n")
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
