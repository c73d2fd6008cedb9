"""The plants of a Monte Carlo set: what is drawn, from which distribution, and how sample i follows from
the seed.

Distributions. Every interval [lo, hi] below is widened by ``margin · (hi − lo)`` on each side (``--margin``,
default 0.1), θ's by ``theta_margin`` if given (``--theta-margin``: a box wrong by that much, the rest of the
set as it was); the phases are not. θ is uniform over Table 2's box (``parameter_box``) so widened, and each
physical parameter follows from its θ at the scenario's nominal mass and the sample's own bulk modulus βe
(the nominal one if βe is not drawn):

    friction      plant.viscous_friction_n_s_per_m     m·θ1,   θ1 in [θ1min, θ1max]
    bulk_modulus  plant.bulk_modulus_pa                m·θ2,   θ2 in [θ2min, θ2max]
    leakage       plant.internal_leakage_m3_per_s_pa   m·θ3/βe, θ3 in [θ3min, θ3max]
    valve_gain    plant.valve_gain_kq                  m·θ4/βe, θ4 in [θ4min, θ4max]
    mass          plant.mass_kg                        [0.8, 1.2]·m                (only if asked)
    spool         plant.valve.spool_dynamics = true, spool_natural_frequency_rad_s  [0.5, 1.5]·ωn
    noise         plant.position_noise.enabled = true, power_m2_s  [0.5, 1.5]·P, a seed per sample
    disturbance   amplitudes of d1, d2  [0.5, 1.5]·nominal; phases uniform over [0, 2π)
    period        simulation.controller_period_s       [0.5, 1.5]·h, the plant's step kept  (only if asked)
    delay         simulation.input_delay_periods       d or d + 1, equally likely   (only if asked)

Sample i of seed S draws each quantity j (its place in this table) from ``numpy.random.default_rng([S, i, j])``:
a sample depends on (S, i) alone, whatever the number of workers or the chunking, and asking for one more
quantity changes no other quantity's θ or value, except that Ci and kq follow a drawn βe (their θ3, θ4 do not).

Why θ, not the physical parameters, is drawn: θ3 = βe·Ci/m and θ4 = βe·kq/m carry βe. Drawn independently of
βe at a 10 % margin, Ci and kq put θ3, θ4 far outside the box (θ4 down to 0.086 against θ4min = 0.12 on
Case 2's box: a soft oil with a low-gain valve), where the projection (14) cannot follow and the robust gain
(43) does not hold. A set is drawn about the box the controllers are given: θ over it and the margin's share
of its width beyond on each side (at the default 10 %, about half of the plants have some θ outside the box
itself, none by more than 10 % of its width), and ``--theta-margin`` asks for a box wrong by a chosen share.
Drawing the mass (a load the controllers' model does not know) moves every θ by m/m′ too: such a set tests
the box wider than written.

"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from ehservo import _core
from ehservo.scenarios import load_case, load_case_text, loop_overrides, toml_document

DEFAULT_MARGIN = 0.1


class MonteCarloError(ValueError):
    """Bad Monte Carlo input, found before any run: the message names what is wrong."""


@dataclass(frozen=True)
class Interval:
    """One drawn value: uniform over [lo, hi], widened by the margin (Ci, kq: at the nominal βe)."""

    key: str
    lo: float
    hi: float
    integer: bool = False

    def widened(self, margin: float) -> tuple[float, float]:
        w = margin * (self.hi - self.lo)
        return self.lo - w, self.hi + w


@dataclass(frozen=True)
class Uncertainty:
    name: str
    default: bool  # drawn unless --vary names the set
    intervals: Callable[[dict], list[Interval]]  # from the scenario's to_dict()
    fixed: Callable[[dict], dict] = lambda d: {}  # keys set alongside (switches)
    phases: Callable[[dict], list[str]] = lambda d: []  # keys drawn uniform over [0, 2π)
    seed_key: Optional[str] = None  # a key drawn as a seed in [1, 2³¹)
    # Factor from the value at the nominal βe to the value at the sample's (`drawn` so far): θ3, θ4 → Ci, kq.
    at_drawn_bulk: bool = False
    of_theta: bool = False  # an interval of θ's box: widened by theta_margin if the set has one

    def draw(self, rng: np.random.Generator, d: dict, margin: float, drawn: dict) -> dict:
        out = dict(self.fixed(d))
        scale = _nominal_per_drawn_bulk(d, drawn) if self.at_drawn_bulk else 1.0
        for iv in self.intervals(d):
            lo, hi = iv.widened(0.0 if iv.integer else margin)
            out[iv.key] = (int(rng.integers(int(lo), int(hi) + 1)) if iv.integer
                           else float(rng.uniform(lo, hi)) * scale)
        for key in self.phases(d):
            out[key] = float(rng.uniform(0.0, 2 * math.pi))
        if self.seed_key:
            out[self.seed_key] = int(rng.integers(1, 2**31))
        return out


def _theta(d: dict, i: int) -> tuple[float, float]:
    return float(d["parameter_box"]["theta_min"][i]), float(d["parameter_box"]["theta_max"][i])


def _box(key: str, i: int, per: Callable[[dict], float]) -> Callable[[dict], list[Interval]]:
    def intervals(d: dict) -> list[Interval]:
        lo, hi = _theta(d, i)
        return [Interval(key, lo * per(d), hi * per(d))]
    return intervals


def _relative(key: str, path: Sequence[str], lo: float, hi: float) -> Callable[[dict], list[Interval]]:
    def intervals(d: dict) -> list[Interval]:
        value = d
        for p in path:
            value = value[p]
        return [Interval(key, lo * float(value), hi * float(value))]
    return intervals


def _mass(d: dict) -> float:
    return float(d["plant"]["mass_kg"])


def _mass_per_bulk(d: dict) -> float:
    return float(d["plant"]["mass_kg"]) / float(d["plant"]["bulk_modulus_pa"])


def _nominal_per_drawn_bulk(d: dict, drawn: dict) -> float:
    nominal = float(d["plant"]["bulk_modulus_pa"])
    return nominal / float(drawn.get("plant.bulk_modulus_pa", nominal))


def _disturbance_amplitudes(d: dict) -> list[Interval]:
    amplitudes = {n: float(d["disturbances"][n]["amplitude"]) for n in d["disturbances"]}
    return [Interval(f"disturbances.{n}.amplitude", *sorted((0.5 * a, 1.5 * a))) for n, a in amplitudes.items()]


def _delay(d: dict) -> list[Interval]:
    delay = int(d["simulation"]["input_delay_periods"])
    return [Interval("simulation.input_delay_periods", delay, delay + 1, integer=True)]


UNCERTAINTIES: tuple[Uncertainty, ...] = (
    Uncertainty("friction", True, _box("plant.viscous_friction_n_s_per_m", 0, _mass), of_theta=True),
    Uncertainty("bulk_modulus", True, _box("plant.bulk_modulus_pa", 1, _mass), of_theta=True),
    Uncertainty("leakage", True, _box("plant.internal_leakage_m3_per_s_pa", 2, _mass_per_bulk), at_drawn_bulk=True,
                of_theta=True),
    Uncertainty("valve_gain", True, _box("plant.valve_gain_kq", 3, _mass_per_bulk), at_drawn_bulk=True,
                of_theta=True),
    Uncertainty("mass", False, _relative("plant.mass_kg", ("plant", "mass_kg"), 0.8, 1.2)),
    Uncertainty("spool", True,
                _relative("plant.valve.spool_natural_frequency_rad_s",
                          ("plant", "valve", "spool_natural_frequency_rad_s"), 0.5, 1.5),
                fixed=lambda d: {"plant.valve.spool_dynamics": True}),
    Uncertainty("noise", True,
                _relative("plant.position_noise.power_m2_s", ("plant", "position_noise", "power_m2_s"), 0.5, 1.5),
                fixed=lambda d: {"plant.position_noise.enabled": True}, seed_key="plant.position_noise.seed"),
    Uncertainty("disturbance", True, _disturbance_amplitudes,
                phases=lambda d: [f"disturbances.{n}.phase_rad" for n in d["disturbances"]]),
    Uncertainty("period", False,
                _relative("simulation.controller_period_s", ("simulation", "controller_period_s"), 0.5, 1.5)),
    Uncertainty("delay", False, _delay),
)
NAMES = tuple(u.name for u in UNCERTAINTIES)
DEFAULT_VARY = tuple(u.name for u in UNCERTAINTIES if u.default)
# How θ's physical parameters follow from the draws; a stored tuning study resumes only on the same.
PLANT_DRAW = "theta over the box; Ci, kq at the sample's bulk modulus"


@dataclass(frozen=True)
class PlantSet:
    """What a Monte Carlo set is: a scenario (its text, so a remote worker needs no file), the overrides on
    it, the quantities drawn, the margins and the seed. Sample i is a function of this and i alone."""

    text: str
    name: str
    overrides: tuple  # ((dotted_key, value), ...)
    vary: tuple
    margin: float
    seed: int
    theta_margin: Optional[float] = None  # θ's intervals' margin; None: `margin`

    @classmethod
    def of_scenario(cls, path: Path, overrides: dict, *, vary: Sequence[str], margin: float, seed: int,
                    theta_margin: Optional[float] = None) -> "PlantSet":
        """The set on a scenario file, its every value written out (a controller with base = "C1" too), so a
        sample or a tuning trial can override any key. Raises ConfigError if the file does not load."""
        text = toml_document(load_case(path).to_dict(), f"{path}, every value written out")
        return cls(text=text, name=str(path), overrides=tuple(overrides.items()), vary=tuple(vary), margin=margin,
                   seed=seed, theta_margin=theta_margin)

    def margin_of(self, u: Uncertainty) -> float:
        return self.theta_margin if u.of_theta and self.theta_margin is not None else self.margin

    def margins(self) -> str:
        """"margin 0.1", or "margin 0.1, θ's 0.3" with a theta_margin: as reports print the set."""
        return f"margin {self.margin:g}" + (f", θ's {self.theta_margin:g}" if self.theta_margin is not None else "")

    def base(self) -> _core.CaseConfig:
        return load_case_text(self.text, self.name, dict(self.overrides))

    def draws(self, i: int, d: Optional[dict] = None) -> dict:
        """The drawn values of sample i: {dotted_key: value}."""
        d = d if d is not None else self.base().to_dict()
        out: dict = {}
        for j, u in enumerate(UNCERTAINTIES):
            if u.name in self.vary:
                out.update(u.draw(np.random.default_rng([self.seed, i, j]), d, self.margin_of(u), out))
        return out

    def sample(self, i: int, base: Optional[_core.CaseConfig] = None,
               d: Optional[dict] = None, extra: Optional[dict] = None) -> tuple[dict, _core.CaseConfig]:
        """Sample i: its drawn values and its scenario, `extra` overrides on top (an ablation). `base`, `d`:
        base() and its to_dict(), if at hand."""
        drawn = self.draws(i, d)
        overrides = dict(self.overrides)
        if "simulation.controller_period_s" in drawn:  # the plant keeps its integration step
            overrides.update(loop_overrides(base or self.base(), drawn["simulation.controller_period_s"]))
        return drawn, load_case_text(self.text, self.name, {**overrides, **drawn, **(extra or {})})


# The quantities the plant's modes depend on together: the plant step's stability (RK4's region for the fastest
# mode, the oil spring's βe·A²/(V·m) with its damping, the spool) is checked at every corner of their intervals.
JOINT = ("friction", "bulk_modulus", "leakage", "valve_gain", "mass", "spool", "period")


PERIOD_KEY = "simulation.controller_period_s"


def _points(iv: Interval, d: dict, lo: float, hi: float) -> tuple:
    """Where in [lo, hi] the check loads a value: its ends, and for the controller period also the longest whole
    multiple of the scenario's plant step inside: a drawn period keeps the plant step at most that step
    (loop_overrides), and it is exactly that step, its largest, at a multiple."""
    if iv.key != PERIOD_KEY:
        return (lo, hi)
    step = float(d["simulation"]["controller_period_s"]) / int(d["simulation"]["plant_substeps"])
    inside = math.floor(hi / step * (1 + 1e-12)) * step
    return (lo, hi, inside) if lo < inside < hi else (lo, hi)


def _ends(u: Uncertainty, d: dict, margin: float, drawn: dict) -> list[dict]:
    """u's values at each corner of its widened intervals (and the period's worst point), as draw() gives them
    after `drawn`."""
    scale = _nominal_per_drawn_bulk(d, drawn) if u.at_drawn_bulk else 1.0
    ends = []
    for iv in u.intervals(d):
        lo, hi = iv.widened(0.0 if iv.integer else margin)
        ends.append([(iv.key, int(v) if iv.integer else v * scale) for v in _points(iv, d, lo, hi)])
    return [{**u.fixed(d), **dict(corner)} for corner in itertools.product(*ends)]


def corners(plants: "PlantSet", d: dict) -> list[dict]:
    """Every corner of the drawn JOINT quantities' widened intervals, each as the draws a sample there would
    have (Ci and kq at the corner's βe)."""
    out = [{}]
    for u in (u for u in UNCERTAINTIES if u.name in plants.vary and u.name in JOINT):
        out = [{**c, **v} for c in out for v in _ends(u, d, plants.margin_of(u), c)]
    return out


def plant_table(d: dict, values: dict) -> dict:
    """The plant table of a sample (or a corner): the scenario's (`d`, to_dict()) with the drawn plant.* values."""
    return {**d["plant"], **{k.removeprefix("plant."): v for k, v in values.items() if k.startswith("plant.")}}


def _shown(values: dict) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in values.items() if not isinstance(v, bool))


def check_plant_set(plants: PlantSet) -> _core.CaseConfig:
    """Refuses, before any run, a set whose widened intervals leave what is physical or what the scenario
    accepts: each quantity's ends alone, then every corner of the JOINT quantities together, must load and
    validate as the scenario's values. Returns the base scenario."""
    try:
        base = plants.base()
    except _core.ConfigError as exc:
        raise MonteCarloError(f"{plants.name}: {exc}") from None
    unknown = [v for v in plants.vary if v not in NAMES]
    if unknown:
        raise MonteCarloError(f"--vary {unknown[0]}: no such quantity (known: {', '.join(NAMES)})")
    for flag, margin in (("--margin", plants.margin), ("--theta-margin", plants.theta_margin)):
        if margin is not None and not (margin >= 0 and math.isfinite(margin)):
            raise MonteCarloError(f"{flag} {margin}: must be a finite number >= 0")
    drawn = [u for u in UNCERTAINTIES if u.name in plants.vary]
    if plants.theta_margin is not None and not any(u.of_theta for u in drawn):
        raise MonteCarloError(f"--theta-margin {plants.theta_margin:g}: --vary draws no component of θ "
                              f"(friction, bulk_modulus, leakage, valve_gain)")
    d = base.to_dict()

    def flag(u: Uncertainty) -> str:
        theta = u.of_theta and plants.theta_margin is not None
        return f"--theta-margin {plants.margin_of(u):g}" if theta else f"--margin {plants.margin_of(u):g}"

    def refusal(values: dict) -> Optional[str]:
        overrides = {**dict(plants.overrides), **values}
        if PERIOD_KEY in values:
            overrides.update(loop_overrides(base, values[PERIOD_KEY]))
        try:
            load_case_text(plants.text, plants.name, overrides)
        except _core.ConfigError as exc:
            return f"{exc.issues[0][1]}: {exc.issues[0][2]}"
        return None

    for u in drawn:
        for iv in u.intervals(d):
            lo, _ = iv.widened(0.0 if iv.integer else plants.margin_of(u))
            if iv.lo >= 0 > lo:  # a signed quantity (a disturbance's amplitude) may be negative
                raise MonteCarloError(
                    f"{flag(u)} makes {u.name} non-physical: {iv.key} would reach {lo:.4g} "
                    f"(from [{iv.lo:.4g}, {iv.hi:.4g}]); it must stay >= 0")
        for values in _ends(u, d, plants.margin_of(u), {}):
            why = refusal(values)
            if why:
                raise MonteCarloError(f"{flag(u)}: {u.name} at an extreme of its interval, {_shown(values)}, is "
                                      f"refused: {why}")
    joint = corners(plants, d)
    for values in joint if sum(u.name in JOINT for u in drawn) > 1 else ():  # one alone: checked above
        why = refusal(values)
        if why:
            raise MonteCarloError(f"{', '.join(sorted({flag(u) for u in drawn if u.name in JOINT}))}: the plants at "
                                  f"a corner of the drawn intervals ({_shown(values)}) are refused: {why}")
    return base
