"""The paper profile: the choices the paper leaves open, fitted to its published ablation rows.

Tables 3 and 4 of the paper print max |e| and the "Mean Square σ" of PPARC and
PPRC in Cases 1 and 2. Those controllers contain no network, so their errors
are set by the plant, the disturbances, the gains and the robust terms, all
printed except the choices below (``OPEN_CHOICES``). ``calibrate`` fits them,
one set for every case, to the four rows' max |e| and RMS e (the paper's "Mean
Square σ" read as the root of the mean square: it is 0.58-0.71 of max |e|,
a sinusoid's ratio; a mean square of errors of 1e-4 m would be 1e-8 m²).

Objective: the sum over the rows and both metrics of ln(ours / paper)²: a
factor of two too large and of two too small weigh the same, and no row's
scale dominates. A run that diverges scores a ratio of 10⁶.

Optimiser: SciPy's differential evolution over the fitted choices in log10
(seeded, deferred updating), PPRC's reading of θ̂ an integer variable; then,
for each reading, a least-squares polish from DE's best (SciPy's
``least_squares`` on the eight log-ratios), so every reading is judged at its
own best values. The profile is the reading with the lowest polished
objective. Every objective's rows are tasks on Dask (``ehservo.cluster``), so
the result is the same for any number of workers.

What the rows cannot say: with the networks off the weight-error bounds w̄1,
w̄2 of φ2, φ3 do not enter (they stay 0, an assumption of C1's predictions),
and a scale on φ2 is the same as one on 1/σ1 (ks2 = φ2/(4σ1)): fitting σ1 fits
it. σ2 and Case 1's x1(0) are held (``hold``): reported over their ranges.
C1's rows and Case 2's C2 stay out of the fit: they are predictions, given for
every polished fit, so their spread across fits of the rows shows.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional, Sequence, TextIO

import numpy as np

from ehservo import _core, theta
from ehservo.paper import PUBLISHED, comparison
from ehservo.progress import Progress
from ehservo.report import format_ratio
from ehservo.scenarios import case_path, load_case, toml_literal


FITTED_METRICS = ("max_abs_e", "rms_e")
PPRC_KEY = {1: "C3", 2: "C4"}
TOLERANCE = 0.20  # the aim of the issue: every fitted row within 20 % on both metrics


@dataclass(frozen=True)
class OpenChoice:
    """A value the paper leaves open: the scenario keys it sets, in which cases, and its search range."""

    name: str
    keys: tuple[str, ...]
    low: float
    high: float
    log: bool
    cases: tuple[int, ...] = (1, 2)
    doc: str = ""
    hold: Optional[float] = None  # not fitted: the rows do not determine it (its sensitivity says so), held here
    also: tuple[tuple[int, str], ...] = ()  # (case, key): set to the same value there (gains "equal to C1's")

    def to_search(self, value: float) -> float:
        return math.log10(value) if self.log else value

    def from_search(self, x: float) -> float:
        return 10.0 ** x if self.log else float(x)

    def search_bounds(self) -> tuple[float, float]:
        return (self.to_search(self.low), self.to_search(self.high))


OPEN_CHOICES = (
    OpenChoice("sigma1", ("controllers.C1.robust.sigma1_m2_s3",), 1e-4, 10.0, True,
               also=((2, "controllers.C2.robust.sigma1_m2_s3"),),  # Case 2's ARC+ESO+NN: its gains are C1's
               doc="σ1 of ks2 = φ2/(4σ1) (37): the larger, the softer the robust term of the velocity step"),
    OpenChoice("sigma2", ("controllers.C1.robust.sigma2_m2_s5",), 1.0, 1e6, True, hold=1e3,
               also=((2, "controllers.C2.robust.sigma2_m2_s5"),),
               doc="σ2 of ks3 = φ3/(4θ4min σ2) (43): the same for the pressure step. Held, a constraint and not "
                   "the rows' verdict: 1e3 is the one decade at which the 10 kHz loop is clean in Cases 1-3 "
                   "(README: Sampled-loop margin); over its range it does move the PPRC rows (below)"),
    OpenChoice("load_spring", ("plant.unmodelled.load_spring_n_per_m",), 100.0, 3e4, True,
               doc="f1 of (50): a linear spring on the load, N/m"),
    OpenChoice("quadratic_drag", ("plant.unmodelled.quadratic_drag_n_s2_per_m2",), 100.0, 5e4, True,
               doc="f1 of (50): a drag quadratic in velocity, N·s²/m²"),
    OpenChoice("external_leakage", ("plant.unmodelled.external_leakage_1_m3_per_s_pa",
                                    "plant.unmodelled.external_leakage_2_m3_per_s_pa"), 1e-15, 2e-11, True,
               doc="f2 of (50): each chamber's external leakage, m³/(s·Pa)"),
    OpenChoice("case1_x1_0", ("initial_state.position_m",), 0.0105, 0.0295, False, cases=(1,), hold=0.015,
               doc="Case 1's x1(0): Remark 1 asks |x1(0) − x1d(0)| < ρ0 = 0.01 m, x1d(0) = 0.02 m; the last 5 s "
                   "forget it (below: the same objective over its range), so held at 0.015 m, half the funnel"),
)
FITTED = tuple(c for c in OPEN_CHOICES if c.hold is None)
PPRC_READINGS = ("initial", "nominal", "centre")
"""What PPRC's frozen θ̂ is: θ̂(0) as printed, the nominal θ of Table 1, or the centre of Table 2's box."""


def pprc_theta(case: int, reading: str) -> list[float]:
    """PPRC's θ̂ in Case `case` under `reading`."""
    d = load_case(case).to_dict()
    if reading == "initial":
        return list(d["controllers"]["C1"]["initial_theta"])
    if reading == "nominal":
        return theta.of_plant(d["plant"]).tolist()
    if reading == "centre":
        box = d["parameter_box"]
        return [(lo + hi) / 2 for lo, hi in zip(box["theta_min"], box["theta_max"])]
    raise ValueError(f"unknown PPRC reading {reading!r} (one of {', '.join(PPRC_READINGS)})")


def overrides(case: int, key: str, values: dict[str, float], reading: str) -> dict[str, Any]:
    """The scenario overrides of one row: every choice of this case, and PPRC's θ̂ for PPRC rows."""
    out: dict[str, Any] = {}
    for choice in OPEN_CHOICES:
        if case in choice.cases and choice.name in values:
            for k in choice.keys + tuple(k for c, k in choice.also if c == case):
                out[k] = float(values[choice.name])
    if key == PPRC_KEY[case]:
        out[f"controllers.{key}.initial_theta"] = pprc_theta(case, reading)
    return out


def row_metrics(case: int, key: str, values: dict[str, float], reading: str,
                extra: Optional[dict[str, Any]] = None) -> dict:
    """One row run: its tracking metrics (a Dask task: a plain function of plain arguments)."""
    ov = overrides(case, key, values, reading)
    ov.update(extra or {})
    config = load_case(case, ov)
    return _core.simulate(config, key, trace=False).metrics


def ratio(ours: Optional[float], paper: float, diverged: bool) -> float:
    return 1e6 if diverged or ours is None or not math.isfinite(ours) or ours <= 0 else ours / paper


def objective(metrics: Sequence[dict]) -> float:
    """Σ over the published rows (in PUBLISHED's order) and both metrics of ln(ours / paper)²."""
    total = 0.0
    for row, m in zip(PUBLISHED, metrics):
        for name in FITTED_METRICS:
            total += math.log(ratio(m[name], getattr(row, name), m["diverged"])) ** 2
    return total


class RowRunner:
    """Runs rows on a Dask client, or in this process when client is None (in the given order). `progress`
    (an ehservo.progress.Progress, or None) hears of every set of rows run: its rate-limited line says the job
    goes on."""

    def __init__(self, client=None):
        self.client = client
        self.progress = None
        self.sets = 0

    def run(self, tasks: Sequence[tuple]) -> list[dict]:
        if self.client is None:
            out = [row_metrics(*t) for t in tasks]
        else:
            out = self.client.gather(self.client.map(row_metrics, *zip(*tasks), pure=False))
        self.sets += 1
        if self.progress is not None:
            self.progress.advance(0, f"{self.sets} row sets run")
        return out


def _values(x: Sequence[float]) -> dict[str, float]:
    """Every choice's value: the held ones, and the fitted ones from the search vector x."""
    values = {c.name: c.hold for c in OPEN_CHOICES if c.hold is not None}
    values.update({c.name: c.from_search(v) for c, v in zip(FITTED, x)})
    return values


def _row_tasks(values: dict, reading: str) -> list[tuple]:
    return [(row.case, row.key, values, reading) for row in PUBLISHED]


@dataclass
class Calibration:
    values: dict[str, float]
    reading: str
    objective: float
    rows: list[dict]            # per published row: ours, the paper's, the ratios
    readings: dict[str, dict]   # per PPRC reading, polished at its own best values: values, objective, rows
    sensitivity: list[dict]     # per fitted choice: % change of every row's metric for a 10 % step
    held: list[dict]            # per held choice: the objective and the rows' ratios at the ends of its range
    predictions: list[dict]     # the withheld rows under each reading's fit
    seed: int
    generations: int
    population: int
    evaluations: int

    def to_json(self) -> dict:
        return asdict(self)


def sensitivity(values: dict[str, float], reading: str, runner: RowRunner) -> list[dict]:
    """For each fitted choice: the % change of every row's max |e| and RMS e for a 10 % step of the choice
    (×1.1, or ÷1.1 at the top of its range): the same step for every choice, so the rows compare."""
    tasks, steps = [], []
    for choice in FITTED:
        v = values[choice.name]
        up = v * 1.1 if v * 1.1 <= choice.high else v / 1.1
        moved = dict(values, **{choice.name: up})
        steps.append((choice, v, up))
        tasks += _row_tasks(moved, reading)
    base = runner.run(_row_tasks(values, reading))
    moved_metrics = runner.run(tasks)
    out = []
    for i, (choice, v, up) in enumerate(steps):
        rows = moved_metrics[i * len(PUBLISHED):(i + 1) * len(PUBLISHED)]
        entry = {"choice": choice.name, "from": v, "to": up, "rows": []}
        for row, b, m in zip(PUBLISHED, base, rows):
            entry["rows"].append({
                "case": row.case, "key": row.key,
                **{f"{name}_change": (m[name] / b[name] - 1) if b[name] and m[name] is not None else None
                   for name in FITTED_METRICS}})
        out.append(entry)
    return out


def calibrate(*, seed: int = 1, generations: int = 30, population: int = 8, client=None,
              progress: Optional[TextIO] = None) -> Calibration:
    """Fits FITTED and PPRC's reading to PUBLISHED (see the module's docstring): one global search with the
    reading as an integer variable, then each reading polished from its best values; the profile is the
    reading whose polished fit has the lowest objective. Progress of each phase on `progress`
    (ehservo.progress: a bar in a terminal, rate-limited lines elsewhere)."""
    from scipy.optimize import differential_evolution

    runner = RowRunner(client)
    evaluations = 0
    best = math.inf
    members = population * (len(FITTED) + 1)  # scipy's population: popsize × the number of parameters

    def evaluate_all(_func, xs) -> list[float]:
        # DE's map-like callable: each member's objective, its rows run as tasks across the cluster
        nonlocal evaluations, best
        xs = list(xs)
        tasks = [t for x in xs for t in _row_tasks(_values(x[:-1]), PPRC_READINGS[int(round(x[-1]))])]
        metrics = runner.run(tasks)
        n = len(PUBLISHED)
        energies = [objective(metrics[i * n:(i + 1) * n]) for i in range(len(xs))]
        evaluations += len(xs)
        best = min(best, *energies)
        search.advance(len(xs), f"best objective {best:.4g}")
        return energies

    # tol = 0: every generation runs, so the search evaluates the population once and then once a generation
    with Progress(members * (generations + 1), progress, "evaluations", "calibrate: global search") as search:
        result = differential_evolution(
            lambda x: math.nan,  # never called: evaluate_all computes every member (workers=)
            [c.search_bounds() for c in FITTED] + [(0, len(PPRC_READINGS) - 1)], seed=seed, popsize=population,
            maxiter=generations, tol=0.0, polish=False, updating="deferred", workers=evaluate_all,
            integrality=[False] * len(FITTED) + [True])
    start = _values(result.x[:-1])
    readings = {}
    with Progress(len(PPRC_READINGS), progress, "readings", "calibrate: polishing each reading of PPRC's θ̂") as bar:
        runner.progress = bar
        for r in PPRC_READINGS:
            readings[r] = polish(start, r, runner)
            bar.advance(1, f"{r}: objective {readings[r]['objective']:.4g}")
    reading = min(PPRC_READINGS, key=lambda r: readings[r]["objective"])
    values = readings[reading]["values"]
    with Progress(3, progress, "studies", "calibrate: sensitivity, held ranges, predictions") as bar:
        runner.progress = bar
        fitted = runner.run(_row_tasks(values, reading))
        found = {}
        for name, study in (("sensitivity", lambda: sensitivity(values, reading, runner)),
                            ("held", lambda: held_ranges(values, reading, runner)),
                            ("predictions", lambda: predictions({r: readings[r]["values"] for r in PPRC_READINGS},
                                                                runner))):
            found[name] = study()
            bar.advance(1, name)
    runner.progress = None
    return Calibration(values=values, reading=reading, objective=objective(fitted),
                       rows=comparison(PUBLISHED, fitted), readings=readings, sensitivity=found["sensitivity"],
                       held=found["held"], predictions=found["predictions"],
                       seed=seed, generations=generations, population=population,
                       evaluations=evaluations + sum(r["evaluations"] for r in readings.values()))


def polish(values: dict[str, float], reading: str, runner: RowRunner) -> dict:
    """Least squares on the eight log-ratios over the fitted choices (log10, within their ranges), from
    `values`, with PPRC's θ̂ read as `reading`: that reading's own best values, objective and rows."""
    from scipy.optimize import least_squares

    evaluations = 0

    def residuals(x) -> np.ndarray:
        nonlocal evaluations
        evaluations += 1
        trial = dict(values, **{c.name: c.from_search(v) for c, v in zip(FITTED, x)})
        metrics = runner.run(_row_tasks(trial, reading))
        return np.array([math.log(ratio(m[n], getattr(row, n), m["diverged"]))
                         for row, m in zip(PUBLISHED, metrics) for n in FITTED_METRICS])

    lo, hi = np.array([c.search_bounds() for c in FITTED]).T
    x0 = np.clip([c.to_search(values[c.name]) for c in FITTED], lo, hi)
    result = least_squares(residuals, x0, bounds=(lo, hi), diff_step=0.02, max_nfev=60)
    best = dict(values, **{c.name: c.from_search(v) for c, v in zip(FITTED, result.x)})
    metrics = runner.run(_row_tasks(best, reading))
    return {"values": best, "objective": objective(metrics), "rows": comparison(PUBLISHED, metrics),
            "evaluations": evaluations}


def held_ranges(values: dict[str, float], reading: str, runner: RowRunner) -> list[dict]:
    """Each held choice at the ends of its range (and a decade either side of σ2's hold): the objective and
    every row's ratios, the rest as fitted."""
    out = []
    for choice in OPEN_CHOICES:
        if choice.hold is None:
            continue
        points = sorted({choice.low, choice.high} | ({choice.hold / 10, choice.hold * 10} if choice.log else set()))
        for v in points:
            metrics = runner.run(_row_tasks(dict(values, **{choice.name: v}), reading))
            out.append({"choice": choice.name, "value": v, "objective": objective(metrics),
                        "rows": comparison(PUBLISHED, metrics)})
    return out


# The withheld rows: C1 in both cases, Case 2's C2 (ARC+ESO+NN).
PREDICTED = ((1, "C1"), (2, "C1"), (2, "C2"))


def predictions(fits: dict[str, dict], runner: RowRunner) -> list[dict]:
    """max |e| and RMS e of the withheld rows under each fit (name → values, PPRC's reading by the name)."""
    tasks = [(case, key, values, name) for name, values in fits.items() for case, key in PREDICTED]
    metrics = runner.run(tasks)
    return [{"fit": name, "case": case, "key": key, "max_abs_e": m["max_abs_e"], "rms_e": m["rms_e"]}
            for (case, key, _, name), m in zip(tasks, metrics)]


# -- reports ---------------------------------------------------------------------


def _e(x: Optional[float]) -> str:
    return "n/a" if x is None else f"{x:.3g}"




def profile_variant(cal: Calibration) -> str:
    """The fitted values as a variant file (ehservo.variants): `ehservo reproduce --variant` checks them."""
    lines = ['name = "paper-profile"',
             f'description = "ehservo calibrate --seed {cal.seed}: the open choices fitted to Tables 3-4 '
             f'(objective {cal.objective:.4g}, PPRC θ̂ {cal.reading})"', "", "[all]"]
    scoped: dict[int, list[str]] = {1: [], 2: []}
    for choice in OPEN_CHOICES:
        value = toml_literal(cal.values[choice.name])
        for key in choice.keys:
            if choice.cases == (1, 2):
                lines.append(f'"{key}" = {value}')
            else:
                for case in choice.cases:
                    scoped[case].append(f'"{key}" = {value}')
        for case, key in choice.also:
            scoped[case].append(f'"{key}" = {value}')
    for case in (1, 2):
        scoped[case].append(f'"controllers.{PPRC_KEY[case]}.initial_theta" = '
                            f'{toml_literal(pprc_theta(case, cal.reading))}')
        lines += ["", f"[case{case}]"] + scoped[case]
    return "\n".join(lines) + "\n"


def markdown(cal: Calibration) -> str:
    out = ["# The paper profile: open choices fitted to the published ablation rows", "",
           f"`ehservo calibrate --seed {cal.seed} --generations {cal.generations} --population {cal.population}`: "
           f"{cal.evaluations} evaluations of the four rows; objective Σ ln(ours/paper)² = {cal.objective:.4g}.", "",
           "## Fitted values (one set for every case)", "", "| choice | value | searched | what |", "|---|---|---|---|"]
    for c in OPEN_CHOICES:
        searched = "held" if c.hold is not None else f"{c.low:g} … {c.high:g}{' (log)' if c.log else ''}"
        out.append(f"| {c.name} | {cal.values[c.name]:.4g} | {searched} | {c.doc} |")
    out += [f"| PPRC's θ̂ | {cal.reading} | {', '.join(PPRC_READINGS)} | what PPRC's frozen estimate is |", "",
            "## Residuals", "", "max |e| and RMS e over the metrics window, the last 5 s of each run, as the paper's tables "
            "give them.", "", "| row | max \\|e\\| paper | ours | ratio | RMS e paper | ours | ratio | "
            "Average μ paper | our mean e | our mean \\|e\\| |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in cal.rows:
        out.append(f"| Case {r['case']} {r['key']} {r['label']} | {_e(r['paper_max_abs_e'])} | "
                   f"{_e(r['max_abs_e'])} | {format_ratio(r['max_ratio'])} | {_e(r['paper_rms_e'])} | {_e(r['rms_e'])} | "
                   f"{format_ratio(r['rms_ratio'])} | {_e(r['paper_average'])} | {_e(r['mean_e'])} | "
                   f"{_e(r['mean_abs_e'])} |")
    names = [c.name for c in FITTED]
    out += ["", "## PPRC's reading of θ̂, each at its own best values (polished)", "",
            "| reading | objective | " + " | ".join(names) + " | worst ratio |", "|---|---|" + "---|" * (len(names) + 1)]
    for name, r in cal.readings.items():
        worst = max(max(abs(math.log(row[k])) for k in ("max_ratio", "rms_ratio")) for row in r["rows"])
        out.append(f"| {name}{' (shipped)' if name == cal.reading else ''} | {r['objective']:.4g} | "
                   + " | ".join(f"{r['values'][n]:.3g}" for n in names) + f" | {math.exp(worst):.3f} |")
    out += ["", "## Sensitivity", "",
            "Change of each row's metric for a 10 % step of one fitted choice, max |e| / RMS e, in %:", "",
            "| choice | " + " | ".join(f"Case {r.case} {r.key}" for r in PUBLISHED) + " |",
            "|---|" + "---|" * len(PUBLISHED)]
    for item in cal.sensitivity:
        cells = []
        for r in item["rows"]:
            a, b = r["max_abs_e_change"], r["rms_e_change"]
            cells.append("n/a" if a is None or b is None else f"{100 * a:+.1f} / {100 * b:+.1f}")
        out.append(f"| {item['choice']} ({item['from']:.3g} → {item['to']:.3g}) | " + " | ".join(cells) + " |")
    out += ["", "## Held choices over their range (the rest as shipped)", "",
            "| choice | value | objective | " + " | ".join(f"Case {r.case} {r.key} max, RMS" for r in PUBLISHED) + " |",
            "|---|---|---|" + "---|" * len(PUBLISHED)]
    for item in cal.held:
        cells = ["diverged" if r["diverged"] else f"{format_ratio(r['max_ratio'])}, {format_ratio(r['rms_ratio'])}"
                 for r in item["rows"]]
        out.append(f"| {item['choice']} | {item['value']:.3g} | {item['objective']:.4g} | " + " | ".join(cells) + " |")
    out += ["", "## The withheld rows under each fit (predictions)", "",
            "| fit (PPRC's reading) | " + " | ".join(f"Case {c} {k} max \\|e\\|, RMS e" for c, k in PREDICTED) + " |",
            "|---|" + "---|" * len(PREDICTED)]
    for name in cal.readings:
        cells = [f"{_e(p['max_abs_e'])}, {_e(p['rms_e'])}" for p in cal.predictions if p["fit"] == name]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def write(cal: Calibration, out_dir: Path) -> list[Path]:
    """DIR/calibration.json, calibration.md and paper_profile.toml, each written whole or not at all."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"calibration.json": json.dumps(cal.to_json(), indent=2) + "\n", "calibration.md": markdown(cal),
             "paper_profile.toml": profile_variant(cal)}
    written = []
    for name, text in files.items():
        partial = out_dir / f".{name}.partial"
        partial.write_text(text)
        os.replace(partial, out_dir / name)
        written.append(out_dir / name)
    return written


def shipped_rows() -> list[dict]:
    """The published rows under the shipped case files (the paper profile): ours against the paper's."""
    metrics = []
    for row in PUBLISHED:
        config = load_case(case_path(row.case))
        metrics.append(_core.simulate(config, row.key, trace=False).metrics)
    return comparison(PUBLISHED, metrics)


def print_summary(cal: Calibration, out: TextIO) -> None:
    out.write("fitted: " + ", ".join(f"{k} = {v:.4g}" for k, v in cal.values.items()) +
              f", PPRC θ̂ = {cal.reading}; objective {cal.objective:.4g}\n")
    for r in cal.rows:
        out.write(f"  Case {r['case']} {r['key']:3} {r['label']:6} max|e| (last 5 s) {_e(r['max_abs_e'])} (paper "
                  f"{_e(r['paper_max_abs_e'])}, ratio {format_ratio(r['max_ratio'])}); RMS e {_e(r['rms_e'])} (paper "
                  f"{_e(r['paper_rms_e'])}, ratio {format_ratio(r['rms_ratio'])})\n")
    for name, r in cal.readings.items():
        out.write(f"  PPRC θ̂ {name}, polished at its own best values: objective {r['objective']:.4g}\n")
