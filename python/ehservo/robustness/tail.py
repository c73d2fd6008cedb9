"""Why a controller's tail fails: what its worst plants share, and which change of the loop, the plant or the
law takes each of them back.

Two views of one Monte Carlo set (``runner.run_plants`` rows of one controller):

- **association**: Spearman's rank correlation of max |e| with every drawn value over all the plants, and
  where the worst plants' values sit in the set (their median percentile: 50 % is no preference);
- **ablation** of the k worst plants: each run again with one change at a time (``ablations``): no input
  delay, an ideal valve (no spool dynamics), the nominal bulk modulus (θ3, θ4 kept), no sensor noise, no disturbance,
  θ moved onto the controllers' parameter box (a plant outside it: the box, not the law, was wrong), and for
  PPNARC without its networks, and with the other error transformation. A change that brings a plant back
  to the bulk names what its failure is made of.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ehservo import _core, theta
from ehservo.robustness.plants import PlantSet
from ehservo.robustness.report import _max_error, drawn_keys


@dataclass(frozen=True)
class Association:
    key: str  # the drawn value's dotted key
    spearman: float  # rank correlation with max |e| over every plant
    worst_percentile: float  # median percentile of the worst plants' values within the set (0-100)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0 … n−1, ties at their mean rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    for value in np.unique(x):
        tied = x == value
        if tied.sum() > 1:
            ranks[tied] = ranks[tied].mean()
    return ranks


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (Pearson's of the ranks); nan where either side is constant."""
    rx, ry = _ranks(np.asarray(x, float)), _ranks(np.asarray(y, float))
    if rx.std() == 0 or ry.std() == 0:
        return math.nan
    return float(np.corrcoef(rx, ry)[0, 1])


def worst_samples(rows: Sequence[dict], k: int) -> list[int]:
    """The samples of the k largest max |e| (a diverged run first), worst first."""
    e = _max_error(rows)
    order = np.argsort(-e, kind="stable")[:k]
    return [int(rows[i]["sample"]) for i in order]


def association(rows: Sequence[dict], worst_share: float = 0.05) -> list[Association]:
    """Every drawn value of one controller's rows against max |e|, strongest rank correlation first."""
    e = _max_error(rows)  # a diverged run's inf ranks above every other: ranks are all Spearman uses
    worst = e >= np.quantile(e, 1 - worst_share, method="inverted_cdf")
    out = []
    for key in drawn_keys(rows):
        x = np.array([r[key] for r in rows], float)
        percentile = 100 * _ranks(x) / max(1, len(x) - 1)
        out.append(Association(key, spearman(x, e), float(np.median(percentile[worst]))))
    return sorted(out, key=lambda a: -abs(a.spearman) if math.isfinite(a.spearman) else 0.0)


def _box(base: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.array(base["parameter_box"]["theta_min"], float), np.array(base["parameter_box"]["theta_max"], float)


# Beyond the box by less than this share of its width is on it: the round trip θ → b, βe, Ci, kq → θ is not
# exact, and a plant clipped onto the box must not read as outside it.
BOX_TOLERANCE = 1e-9


def _outside(th: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per component of θ, how far beyond the box in shares of its width: < 0 below, > 0 above, 0 within."""
    width = hi - lo
    share = np.where(th < lo, (th - lo) / width, np.where(th > hi, (th - hi) / width, 0.0))
    return np.where(np.abs(share) > BOX_TOLERANCE, share, 0.0)


def theta_in_box(base: dict, plant: dict) -> dict:
    """Overrides that move a plant's θ onto the parameter box of `base` (each θi clipped to [θi min, θi max]),
    its mass and everything else kept: nothing where θ is inside. (A βe moved moves Ci and kq with it, so θ3
    and θ4 stay where they are put.)"""
    lo, hi = _box(base)
    th = theta.of_plant(plant)
    if not _outside(th, lo, hi).any():
        return {}
    return {f"plant.{k}": v for k, v in theta.physical(np.clip(th, lo, hi), float(plant["mass_kg"])).items()}


def outside_box(base: dict, plant: dict) -> str:
    """The components of a plant's θ outside the parameter box of `base`, with how far in shares of the box's
    width, as "θ4 0.091: 18 % of the box's width below"; "" if none."""
    lo, hi = _box(base)
    th = theta.of_plant(plant)
    return ", ".join(f"θ{i + 1} {t:.3g}: {100 * abs(x):.2g} % of the box's width {'below' if x < 0 else 'above'}"
                     for i, (t, x) in enumerate(zip(th, _outside(th, lo, hi))) if x != 0)


def nominal_bulk_modulus(base: dict, plant: dict) -> dict:
    """Overrides that give a plant the nominal βe (θ2 of `base`'s plant) and keep its θ3 = βe·Ci/m and
    θ4 = βe·kq/m: Ci and kq scaled with it."""
    m = float(plant["mass_kg"])
    th = theta.of_plant(plant)
    th[1] = float(base["plant"]["bulk_modulus_pa"]) / m
    return {f"plant.{k}": v for k, v in theta.physical(th, m).items() if k != "viscous_friction_n_s_per_m"}


def ablations(base: dict, key: str, plant: dict) -> dict[str, dict]:
    """One change at a time, by name: overrides on a sample of a set whose scenario is `base` (to_dict()),
    `plant` the sample's own plant table."""
    spec = base["controllers"][key]
    out = {
        "no delay": {"simulation.input_delay_periods": 0},
        "ideal valve": {"plant.valve.spool_dynamics": False},
        "nominal βe": nominal_bulk_modulus(base, plant),
        "no noise": {"plant.position_noise.enabled": False},
        "no disturbance": {f"disturbances.{n}.amplitude": 0.0 for n in base["disturbances"]},
        "θ in the box": theta_in_box(base, plant),
    }
    if spec["type"] == "ppnarc":
        out["no networks"] = {f"controllers.{key}.networks": False}
        other = "barrier" if spec["error_transformation"] == "linear" else "linear"
        out[f"{other} transformation"] = {f"controllers.{key}.error_transformation": other}
    return out


@dataclass(frozen=True)
class AblationRow:
    sample: int
    change: str  # "as drawn", or a name of ablations()
    max_abs_e: float
    funnel_held: bool | None  # None: the controller has no funnel
    diverged: bool


def sample_plant(plants: PlantSet, i: int, base=None, d: dict | None = None) -> dict:
    """Sample i's plant table, as drawn."""
    return plants.sample(i, base, d)[1].to_dict()["plant"]


def ablate(plants: PlantSet, key: str, samples: Sequence[int], threads: int = 1) -> list[AblationRow]:
    """Each sample as drawn, then with each change of ablations(); in C++ batches (no cluster: k × changes runs)."""
    base = plants.base()
    d = base.to_dict()
    configs, labels = [], []
    for i in samples:
        changes = {"as drawn": {}, **ablations(d, key, sample_plant(plants, i, base, d))}
        for name, extra in changes.items():
            configs.append(plants.sample(i, base, d, extra)[1])
            labels.append((i, name))
    results = _core.run_batch(configs, [key], threads)
    out = []
    for (i, name), per_key in zip(labels, results):
        m = per_key[key]
        share = m["funnel_violation_share"]
        out.append(AblationRow(sample=i, change=name, max_abs_e=float(m["max_abs_e"]),
                               funnel_held=None if share is None or (isinstance(share, float) and math.isnan(share))
                               else share == 0.0, diverged=bool(m["diverged"])))
    return out


def _um(x: float) -> str:
    return "diverged" if not math.isfinite(x) else f"{x * 1e6:.0f}"


def markdown(key: str, label: str, rows: Sequence[dict], assoc: Sequence[Association],
             ablated: Sequence[AblationRow], bulk_p95: float, outside: dict[int, str]) -> list[str]:
    """The two tables, as markdown lines; `outside`: outside_box() of each ablated sample."""
    lines = [f"## Why {key}'s tail fails ({label})", "",
             f"Rank correlation of max |e| with each drawn value and θ over {len(rows)} plants, and the median percentile "
             "of the worst 5 %'s values within the set (50 % is no preference):", "",
             "| drawn value or θ | Spearman | worst 5 % at percentile |", "|---|---|---|"]
    lines += [f"| `{a.key}` | {a.spearman:+.2f} | {a.worst_percentile:.0f} |" for a in assoc]
    samples = list(dict.fromkeys(r.sample for r in ablated))
    changes = list(dict.fromkeys(r.change for r in ablated))
    cell = {(r.sample, r.change): r for r in ablated}
    corners = extreme_draws(rows, samples)
    lines += ["", f"The {len(samples)} worst plants, each run again with one change (max |e| over the metrics "
              f"window in µm; * the funnel left at some sample of the run; the set's 95th percentile is "
              f"{_um(bulk_p95)} µm):", "",
              "| sample | its extreme draws (percentile in the set) | θ outside the box | " + " | ".join(changes) + " |",
              "|---" * (len(changes) + 3) + "|"]
    for i in samples:
        cells = []
        for c in changes:
            r = cell[(i, c)]
            cells.append(("diverged" if r.diverged else _um(r.max_abs_e)) + (" *" if r.funnel_held is False else ""))
        lines.append(f"| {i} | {corners[i] or '—'} | {outside[i] or '—'} | " + " | ".join(cells) + " |")
    return lines + [""]


def extreme_draws(rows: Sequence[dict], samples: Sequence[int], share: float = 0.05) -> dict[int, str]:
    """For each sample, its drawn values in the set's lowest or highest `share`, with their percentile: the
    corner of the box a plant sits in, which a rank correlation over all plants cannot show (the worst may sit
    at both ends of one value)."""
    by_sample = {int(r["sample"]): r for r in rows}
    keys = drawn_keys(rows)
    values = {k: np.array([r[k] for r in rows], float) for k in keys}
    out = {}
    for i in samples:
        found = []
        for k in keys:
            p = float(np.mean(values[k] < by_sample[i][k]))
            if p <= share or p >= 1 - share:
                found.append(f"{k.removeprefix('plant.').removeprefix('disturbances.').removeprefix('theta.')} "
                             f"{100 * p:.0f} %")
        out[i] = ", ".join(found)
    return out


def worst_figure(plants: PlantSet, key: str, sample: int, fixes: dict[str, dict], path, title: str):
    """Sample `sample`'s run as drawn and with each change of `fixes`, over the metrics window: e with ±ρ, and u
    with the valve's saturation."""
    from ehservo.figures import channel, new_figure, save_figure
    from ehservo.scenarios import simulate

    base = plants.base()
    d = base.to_dict()
    limit = float(d["plant"]["valve"]["saturation_v"])
    start = float(d["simulation"]["duration_s"]) - float(d["metrics"]["window_s"])
    fig, axes = new_figure(rows=2, height=2.6)
    for name, extra in {"as drawn": {}, **fixes}.items():
        tr = np.asarray(simulate(plants.sample(sample, base, d, extra)[1], key, trace=True, trace_every=1).trace)
        tr = tr[channel(tr, "t_s") >= start]
        t = channel(tr, "t_s")
        (line,) = axes[0, 0].plot(t, channel(tr, "e_m") * 1e6, linewidth=0.6, label=name)
        rho = channel(tr, "rho_m") * 1e6
        if np.isfinite(rho).any():
            axes[0, 0].plot(t, rho, color=line.get_color(), linestyle=":", linewidth=0.8)
            axes[0, 0].plot(t, -rho, color=line.get_color(), linestyle=":", linewidth=0.8)
        axes[1, 0].plot(t, channel(tr, "u"), color=line.get_color(), linewidth=0.6)
    for y in (limit, -limit):
        axes[1, 0].axhline(y, color="k", linewidth=0.6, linestyle="--")
    axes[0, 0].set_ylabel("e (µm); dotted ±ρ")
    axes[1, 0].set_ylabel("u; dashed: saturation")
    axes[1, 0].set_xlabel("time (s)")
    for ax in axes.flat:
        ax.grid(True, linewidth=0.4, alpha=0.6)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{title}: {key}'s worst plant (sample {sample}) over the metrics window, as drawn and with "
                 "each change that took it back", fontsize=9)
    return save_figure(fig, path)
