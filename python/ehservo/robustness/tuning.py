"""Gains by Optuna: ``ehservo tune``.

Optuna's TPE sampler (seeded) searches one controller's gains, each within the range below, for the least
objective over a fixed Monte Carlo set of plants (``plants.PlantSet``: the same plants for every trial and,
with the same seed, for every controller, so a PID tuned this way meets PPNARC on equal terms), at the
period and delay asked for. A trial's plants run as Dask tasks (``runner.run_plants``); trials follow one
another, so with one seed the study is the same on any number of workers.

Objective (``Objective``): a statistic over the plants of J = max |e| of a run that does not diverge and
holds |u| at or beyond the valve's rated input (saturation_v, clipped by the controller or not) for at most
``max_saturated_share`` of its samples, and J = PENALTY_M for any other run, plus PENALTY_M times the share
of such runs (so a trial with many bad runs still ranks by how many). PENALTY_M = 0.1 m is five times the
trajectory's amplitude: no tracking error comes near it. The same rule for every controller, whether it
clips its output (PID) or not (PPNARC): the saturated share counts the samples either way. The statistic:

    p95     the 95th percentile (the default: the bulk and its near tail)
    worst   the largest J: the worst plant alone
    cvar    the conditional value at risk, the mean J of the worst ``tail_share`` of the plants (0.1: the
            worst tenth), which sees the tail without resting on one plant

With ``funnel_weight_m`` > 0 a run's J also grows by funnel_weight_m times the share of its samples spent
outside its funnel (|e| >= ρ; controllers without one: nothing), so leaving the funnel costs even where max
|e| stays small. For PPNARC the error transformation (linear z1 = e/ρ, or the barrier) may be searched as
well (``transformations``).

Search ranges (log-uniform unless said):

    PPNARC family (ppnarc)  k1, k2, k3 in [2, 400]; eta2_s, eta3_s in [h, 50 h]; robust.sigma1_m2_s3 in
                            [1e-6, 1]; robust.sigma2_m2_s5 in [1, 1e7]; rate_theta × [1e-3, 10] (when it
                            adapts); network.rate_w1, rate_w2 × [1e-2, 10] (when it has networks)
    PID (pid)               kp_per_m in [10, 3000]; ki_per_m_s in [1, 1e5]; kd_s_per_m in [1e-3, 10];
                            kv_s_per_m uniform in [0, 30]

A new study's first trial is the scenario's own gains where they lie inside these ranges (a vector's scale 1), so
the search starts where the file stands and a retuned file is never worse on the tuning's plants.

A study in SQLite storage resumes where it stopped: the trials it holds count toward --trials. (The
sampler's random state is not stored, so a resumed study's later suggestions differ from an unbroken one's.)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, TextIO

import numpy as np

from ehservo.robustness.plants import PLANT_DRAW, PlantSet
from ehservo.progress import Progress
from ehservo.robustness.runner import run_plants

PENALTY_M = 0.1
DEFAULT_MAX_SATURATED_SHARE = 0.01
TUNABLE_TYPES = ("ppnarc", "pid")


class TuningError(ValueError):
    """Bad tuning input, found before any trial."""


@dataclass(frozen=True)
class Gain:
    """One searched value: the key under controllers.<KEY>., its range, and whether it scales a vector."""

    key: str
    low: float
    high: float
    log: bool = True
    scales: Optional[list] = None  # the vector it multiplies (rate_theta, rate_w1, rate_w2)

    def value(self, x: float):
        return [float(v) * x for v in self.scales] if self.scales is not None else x

    def of(self, spec: dict):
        """Its value in a controller's to_dict() entry (the dotted key looked up)."""
        return functools.reduce(lambda d, k: d[k], self.key.split("."), spec)


def search_space(spec: dict, period_s: float) -> list[Gain]:
    """The gains of one controller (its to_dict() entry) and their ranges, at controller period period_s."""
    kind = spec["type"]
    if kind == "pid":
        return [Gain("kp_per_m", 10.0, 3000.0), Gain("ki_per_m_s", 1.0, 1e5), Gain("kd_s_per_m", 1e-3, 10.0),
                Gain("kv_s_per_m", 0.0, 30.0, log=False)]
    if kind != "ppnarc":
        raise TuningError(f"controller type {kind!r} cannot be tuned (tunable: {', '.join(TUNABLE_TYPES)})")
    gains = [Gain("k1", 2.0, 400.0), Gain("k2", 2.0, 400.0), Gain("k3", 2.0, 400.0),
             Gain("eta2_s", period_s, 50 * period_s), Gain("eta3_s", period_s, 50 * period_s),
             Gain("robust.sigma1_m2_s3", 1e-6, 1.0), Gain("robust.sigma2_m2_s5", 1.0, 1e7)]
    if spec["adaptation"]:
        gains.append(Gain("rate_theta", 1e-3, 10.0, scales=list(spec["rate_theta"])))
    if spec["networks"]:
        gains += [Gain("network.rate_w1", 1e-2, 10.0, scales=list(spec["network"]["rate_w1"])),
                  Gain("network.rate_w2", 1e-2, 10.0, scales=list(spec["network"]["rate_w2"]))]
    return gains


STATISTICS = ("p95", "worst", "cvar")
TRANSFORMATIONS = ("linear", "barrier")


@dataclass(frozen=True)
class Objective:
    """What a trial's runs are judged by (the module docstring)."""

    statistic: str = "p95"
    tail_share: float = 0.1
    funnel_weight_m: float = 0.0
    max_saturated_share: float = DEFAULT_MAX_SATURATED_SHARE

    def __post_init__(self):
        if self.statistic not in STATISTICS:
            raise TuningError(f"objective {self.statistic!r} is not one of {', '.join(STATISTICS)}")
        if not 0 < self.tail_share <= 1:
            raise TuningError(f"the tail share must lie in (0, 1], got {self.tail_share}")
        if not (self.funnel_weight_m >= 0 and math.isfinite(self.funnel_weight_m)):
            raise TuningError(f"the funnel weight must be a finite number >= 0 m, got {self.funnel_weight_m}")
        if not 0 <= self.max_saturated_share <= 1:
            raise TuningError(f"the saturated share must lie in [0, 1], got {self.max_saturated_share}")

    def describe(self) -> str:
        what = {"p95": "95th percentile", "worst": "worst plant",
                "cvar": f"CVaR of the worst {100 * self.tail_share:g} %"}[self.statistic]
        funnel = (f" + {self.funnel_weight_m:g} m × share outside the funnel" if self.funnel_weight_m > 0 else "")
        return f"{what} of max |e|{funnel}"

    def of(self, rows: Sequence[dict]) -> float:
        """The objective of one trial's runs."""
        bad = [r["diverged"] or r["saturated_share"] > self.max_saturated_share or r["max_abs_e"] is None
               for r in rows]
        outside = [r.get("funnel_share") for r in rows]
        j = np.array([PENALTY_M if b else r["max_abs_e"] + self.funnel_weight_m * _share(f)
                      for r, b, f in zip(rows, bad, outside)])
        if self.statistic == "p95":
            value = float(np.quantile(j, 0.95, method="inverted_cdf"))
        elif self.statistic == "worst":
            value = float(np.max(j))
        else:  # the mean of the worst ceil(tail_share · n) runs
            worst = np.sort(j)[::-1][:max(1, math.ceil(self.tail_share * len(j) - 1e-9))]
            value = float(np.mean(worst))
        return value + PENALTY_M * float(np.mean(bad))


def _share(x) -> float:
    """A run's share of samples outside its funnel; 0 for a controller without one (None or NaN)."""
    return 0.0 if x is None or not math.isfinite(x) else float(x)


@dataclass
class TuningResult:
    controller: str
    overrides: dict  # the tuned gains (and the loop) as scenario overrides
    best_value: float
    start_value: float  # the objective of the scenario's own gains
    objective: Objective
    trials: list  # (number, value, params) of every finished trial
    study: object


def tune(client, plants: PlantSet, n_plants: int, controller: str, trials: int, seed: int, *,
         objective: Objective = Objective(), transformations: Sequence[str] = (), storage: Optional[str] = None,
         study_name: Optional[str] = None, progress: Optional[TextIO] = None) -> TuningResult:
    """Runs the study (see the module docstring). `plants` already holds the loop's overrides.
    `transformations`: the error transformations PPNARC may take (empty: the scenario's; one: that one; two:
    searched as a categorical parameter). Progress over the trials still to run on `progress`
    (ehservo.progress)."""
    import optuna

    base = plants.base().to_dict()
    spec = base["controllers"][controller]
    period = base["simulation"]["controller_period_s"]
    space = search_space(spec, period)
    transformations = list(dict.fromkeys(transformations))
    unknown = [t for t in transformations if t not in TRANSFORMATIONS]
    if unknown:
        raise TuningError(f"error transformation {unknown[0]!r} is not one of {', '.join(TRANSFORMATIONS)}")
    if transformations and spec["type"] != "ppnarc":
        raise TuningError(f"controller {controller} ({spec['type']}) has no error transformation to choose")

    def evaluate(overrides: dict) -> float:
        return objective_on(client, plants, n_plants, controller, overrides, objective)

    def gains_of(params: dict) -> dict:
        out = {f"controllers.{controller}.{g.key}": g.value(params[g.key]) for g in space}
        if transformations:
            out[f"controllers.{controller}.error_transformation"] = params.get("error_transformation",
                                                                              transformations[0])
        return out

    def trial_objective(trial) -> float:
        params = {g.key: trial.suggest_float(g.key, g.low, g.high, log=g.log) for g in space}
        if len(transformations) > 1:
            params["error_transformation"] = trial.suggest_categorical("error_transformation", transformations)
        return evaluate(gains_of(params))

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # What the trials were measured on: a stored study resumes only on the same.
    setup = json.dumps({"scenario": plants.text, "overrides": [list(o) for o in plants.overrides],
                        "vary": list(plants.vary), "margin": plants.margin, "theta_margin": plants.theta_margin,
                        "plant_draw": PLANT_DRAW, "plant_seed": plants.seed,
                        "plants": n_plants, "controller": controller, "sampler_seed": seed,
                        "objective": dataclasses.asdict(objective), "transformations": transformations},
                       sort_keys=True, default=str)
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed),
                                storage=storage, study_name=study_name or f"{base['name']}-{controller}",
                                load_if_exists=storage is not None)
    stored = study.user_attrs.get("ehservo_setup")
    if stored is None:
        if study.trials:
            raise TuningError(f"study '{study.study_name}' in {storage} was not written by ehservo tune")
        study.set_user_attr("ehservo_setup", setup)
    elif stored != setup:
        raise TuningError(f"study '{study.study_name}' in {storage} was tuned on another setup (scenario, "
                          "overrides, period, delay, plants, seeds, --vary, --margin, --theta-margin, how plants are "
                          "drawn or --max-saturated differ): resume it with the same options, or give --study-name a "
                          "new name")
    if not study.trials:
        own = own_params(spec, space, transformations)
        if own is not None:  # the first trial: the file's own gains, so the search starts where the file stands
            study.enqueue_trial(own)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if progress is not None:
        progress.write(f"tuning {controller}: the scenario's own gains first, on {n_plants} plants\n")
        progress.flush()
    start = evaluate({})
    remaining = max(0, trials - len(done))
    if remaining:
        with Progress(remaining, progress, "trials", f"tuning {controller}") as bar:
            study.optimize(trial_objective, n_trials=remaining, callbacks=[
                lambda s, t: bar.trial(t.number + 1, t.value if t.value is not None else math.nan, s.best_value)])
    best = study.best_trial
    history = [(t.number, t.value, dict(t.params)) for t in study.trials
               if t.state == optuna.trial.TrialState.COMPLETE]
    return TuningResult(controller=controller, overrides=gains_of(best.params), best_value=float(best.value),
                        start_value=start, objective=objective, trials=history, study=study)


def objective_on(client, plants: PlantSet, n_plants: int, controller: str, overrides: dict,
                 objective: Objective, progress: Optional[TextIO] = None, label: str = "") -> float:
    """The objective of `controller` with `overrides` (gains) on plants 0 … n_plants − 1 of `plants`; progress
    of the runs (named `label`) on `progress`."""
    with_gains = dataclasses.replace(plants, overrides=plants.overrides + tuple(overrides.items()))
    return objective.of(run_plants(client, with_gains, n_plants, [controller], progress=progress, label=label))


@dataclass(frozen=True)
class Validation:
    """The file's own gains and the tuned ones on plants of another seed, by the tuning's objective."""

    plants: int
    seed: int
    own_value: float
    tuned_value: float
    improved_on_tuning: bool  # the best trial beat the file's own gains on the tuning plants

    @property
    def adopted(self) -> bool:
        """The tuned gains replace the file's only if they do better where they were tuned and where not."""
        return self.improved_on_tuning and self.tuned_value < self.own_value

    def describe(self) -> str:
        verdict = "adopted" if self.adopted else "not adopted: the file's own gains kept"
        return (f"validated on {self.plants} plants of seed {self.seed}: the file's gains {self.own_value:.4g}, "
                f"the tuned {self.tuned_value:.4g}: {verdict}")


def gains_to_write(result: TuningResult, validation: Optional[Validation]) -> dict:
    """The gains `tuned.toml` gets, as overrides: the tuned, unless a validation did not adopt them ({}: the
    file's own)."""
    return {} if validation is not None and not validation.adopted else result.overrides


def validate(client, plants: PlantSet, n_plants: int, seed: int, result: TuningResult,
             progress: Optional[TextIO] = None) -> Validation:
    """`result`'s gains and the scenario's own on n_plants plants of the same set with seed `seed`; progress
    of each on `progress` (ehservo.progress)."""
    other = dataclasses.replace(plants, seed=seed)
    own = objective_on(client, other, n_plants, result.controller, {}, result.objective, progress,
                       f"validating {result.controller}: the file's gains")
    tuned = objective_on(client, other, n_plants, result.controller, result.overrides, result.objective, progress,
                         f"validating {result.controller}: the tuned gains")
    return Validation(plants=n_plants, seed=seed, own_value=own, tuned_value=tuned,
                      improved_on_tuning=result.best_value < result.start_value)


def own_params(spec: dict, space: Sequence[Gain], transformations: Sequence[str]) -> Optional[dict]:
    """The trial parameters of the controller's own gains (a scaled vector: 1), None if one lies outside its
    range or its error transformation is not among those searched."""
    params = {}
    for g in space:
        value = 1.0 if g.scales is not None else g.of(spec)
        if not g.low <= value <= g.high:
            return None
        params[g.key] = float(value)
    if len(transformations) > 1:
        if spec.get("error_transformation") not in transformations:
            return None
        params["error_transformation"] = spec["error_transformation"]
    return params


def write_trials_csv(path: Path, result: TuningResult) -> None:
    names = sorted({k for _, _, p in result.trials for k in p})
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(",".join(["trial", "objective_m", *names]) + "\n")
        for number, value, params in result.trials:
            f.write(",".join([str(number), repr(value), *(repr(params[n]) if n in params else "" for n in names)])
                    + "\n")


def write_plots(out_dir: Path, result: TuningResult) -> list[Path]:
    """Optuna's optimisation history and parameter importances (PED-ANOVA, no scikit-learn needed)."""
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.visualization.matplotlib import plot_optimization_history, plot_param_importances

    written = []
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # Optuna marks its matplotlib plots and PED-ANOVA experimental: nothing a user here can act on.
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        plots = [("history.png", lambda: plot_optimization_history(result.study))]
        if len(result.trials) >= 2:
            plots.append(("importance.png", lambda: plot_param_importances(
                result.study, evaluator=optuna.importance.PedAnovaImportanceEvaluator())))
        for name, plot in plots:
            ax = plot()
            ax.figure.set_size_inches(7.5, 4.0)
            ax.figure.tight_layout()
            ax.figure.savefig(out_dir / name, dpi=120)
            plt.close(ax.figure)
            written.append(out_dir / name)
    return written


def summary_markdown(title: str, setup: Sequence[str], result: TuningResult,
                     validation: Optional[Validation] = None) -> str:
    worse = result.best_value >= result.start_value
    kept = validation is not None and not validation.adopted
    lines = [f"# {title}", "", *[f"- {s}" for s in setup], "",
             *([f"**No trial beat the scenario's own gains** ({result.start_value:.4g}): the tuned file holds the "
                "best trial's, which are no better; keep the file's.", ""] if worse and validation is None else []),
             *([f"**{'Not adopted' if kept else 'Adopted'}** on {validation.plants} validation plants of seed "
                f"{validation.seed} (the same set, another seed; the same objective): the file's own gains "
                f"{validation.own_value:.4g}, the tuned {validation.tuned_value:.4g}"
                + ("" if validation.improved_on_tuning else "; and no trial beat the file's own gains on the "
                   "tuning plants") + ". "
                + ("`tuned.toml` holds the file's own gains; the table below is the best trial's."
                   if kept else "`tuned.toml` holds the tuned gains."), ""] if validation is not None else []),
             f"Objective (the {result.objective.describe()} over the plants, a bad run counting {PENALTY_M} m, "
             f"plus {PENALTY_M} m × the share of bad runs): the scenario's own gains {result.start_value:.4g}, tuned "
             f"{result.best_value:.4g} after {len(result.trials)} trials.", "", "| gain | tuned |", "|---|---:|"]
    for key, value in result.overrides.items():
        shown = (", ".join(f"{v:.4g}" for v in value) if isinstance(value, list) else value if isinstance(value, str)
                 else f"{value:.4g}")  # a vector, the error transformation by name, a gain
        lines.append(f"| `{key}` | {shown} |")
    lines += ["", "![history](history.png)"] + (["", "![importance](importance.png)"] if len(result.trials) >= 2
                                                  else [])
    return "\n".join(lines) + "\n"
