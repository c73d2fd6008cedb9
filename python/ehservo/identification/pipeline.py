"""identify(): logs and a rig file in, the identified scenario, its numbers and a report out."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from ehservo import _core
from ehservo.identification import equations as eq
from ehservo.identification import outputs
from ehservo.identification.least_squares import Fit, fit
from ehservo.identification.logs import LogError, Segment, read_logs
from ehservo.identification.rules import (NON_NEGATIVE, RELATIVE_FLOOR, WIDEN_FACTOR, Nuisance, identified, trusted,
                                         nuisance_used, parameter_box)

DECIMATION = 5          # cutoff fs/10: 100 Hz at 1 kHz, four times the 25 Hz hydraulic mode (32 Hz at βe = 3.2e8)
WHITENING_ORDER = 4     # vector AR order of the residual's whitening filter, at the decimated rate (20 ms at 1 kHz)
VALIDATION_SHARE = 0.25
PREFIXES = tuple(np.linspace(0.1, 1.0, 10))
Progress = Optional[Callable[[str], None]]


@dataclass(frozen=True)
class Estimate:
    """Both least-squares problems on one set of segments: θ1 and f1's terms from the mechanics, θ2, θ3, θ4 and
    f2's terms from both chambers."""

    mechanics: Fit
    chambers: Fit
    rows: int  # sample rows of the segments

    def parameter(self, name: str) -> tuple[Fit, int]:
        for f in (self.mechanics, self.chambers):
            if name in f.names:
                return f, f.names.index(name)
        raise KeyError(name)

    def column(self, attribute: str, names: Sequence[str]) -> np.ndarray:
        """One attribute of the Fit (estimate, standard_error, lower, upper) for the parameters `names`."""
        return np.array([getattr(f, attribute)[i] for f, i in map(self.parameter, names)])


def min_segment_rows(decimation: int, whitening_order: int) -> int:
    """Shortest usable run: ten whitened rows after the four-point rule's three and the whitening's order."""
    return decimation * (whitening_order + 10) + 3


def estimate(segments: Sequence[Segment], model: eq.KnownModel, period_s: float, *, decimation: int = DECIMATION,
             whitening_order: int = WHITENING_ORDER) -> Estimate:
    """θ and the nuisance terms from contiguous segments (each at least min_segment_rows long): the chambers
    first, whose θ̂4 corrects the mechanics' integral of the pressure force (equations.mechanics_regression)."""
    options = dict(decimation=decimation, whitening_order=whitening_order)
    chambers = fit([eq.chamber_regressions(s, model, period_s) for s in segments], eq.CHAMBER_NAMES,
                   ("chamber 1", "chamber 2"), **options)
    theta4 = chambers.value("theta4")
    mechanics = [eq.mechanics_regression(s, model, period_s, theta4) for s in segments]
    return Estimate(fit(mechanics, eq.MECHANICS_NAMES, ("mechanics",), **options), chambers,
                    sum(len(s) for s in segments))


@dataclass(frozen=True)
class IdentificationResult:
    """What identify() found and wrote. θ arrays are [θ1, θ2, θ3, θ4]; `theta_estimate` is the least-squares
    value whether identified or not, `theta` the one written (the prior's, the centre of the prior box, where
    `identified` is False); `nuisance` by name (equations.MECHANICS_NUISANCE, CHAMBER_NUISANCE)."""

    theta: np.ndarray
    theta_estimate: np.ndarray
    standard_error: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    identified: tuple[bool, ...]
    theta_min: np.ndarray
    theta_max: np.ndarray
    theta_prior: np.ndarray
    nuisance: dict[str, Nuisance]
    estimate: Estimate
    validation_fit_percent: dict[str, float]
    validation_source: str
    prefixes: list[tuple[float, Estimate]]
    files: tuple[Path, ...] = ()

    @property
    def not_identified(self) -> list[str]:
        """The names of the θ components the data do not determine."""
        return [n for n, ok in zip(eq.THETA_NAMES, self.identified) if not ok]


def _nuisance(est: Estimate) -> dict[str, Nuisance]:
    """Each nuisance parameter's estimate and whether the data determine it."""
    out = {}
    for name in eq.MECHANICS_NUISANCE + eq.CHAMBER_NUISANCE:
        f, i = est.parameter(name)
        out[name] = Nuisance(float(f.estimate[i]), float(f.standard_error[i]), float(f.lower[i]), float(f.upper[i]),
                             identified(f.estimate[i], f.lower[i], f.upper[i], name in NON_NEGATIVE))
    return out


def _fit_percent(measured: np.ndarray, replayed: np.ndarray) -> float:
    """100·(1 − ‖y − ŷ‖/‖y − mean(y)‖), as MATLAB's compare."""
    spread = np.linalg.norm(measured - measured.mean())
    return float(100 * (1 - np.linalg.norm(measured - replayed) / spread)) if spread > 0 else float("nan")


def _split(logs, share: float, shortest: int) -> tuple[list[Segment], list[Segment], str]:
    """Training and validation segments: the last log held out, or with one log its last `share` of rows."""
    keep = lambda segs: [s for s in segs if len(s) >= shortest]  # noqa: E731
    if len(logs) > 1:
        return (keep([s for log in logs[:-1] for s in log.segments]), keep(list(logs[-1].segments)),
                f"the last log, {logs[-1].path.name}")
    log = logs[0]
    cut = round((1 - share) * log.usable_rows)
    training, validation, start = [], [], 0
    for s in log.segments:
        here = min(max(cut - start, 0), len(s))
        training.append(s.part(0, here))
        validation.append(s.part(here, len(s)))
        start += len(s)
    return keep(training), keep(validation), f"the last {share * 100:g} % of {log.path.name}"


def prefix(segments: Sequence[Segment], fraction: float) -> list[Segment]:
    """The first `fraction` of the rows of segments, in order."""
    left = round(fraction * sum(len(s) for s in segments))
    out = []
    for s in segments:
        if left <= 0:
            break
        out.append(s.part(0, min(left, len(s))))
        left -= len(s)
    return out


def identify(logs: Sequence[Path], rig: Path, out_dir: Path, *, progress: Progress = None,
             widen_factor: float = WIDEN_FACTOR, relative_floor: float = RELATIVE_FLOOR,
             decimation: int = DECIMATION, whitening_order: int = WHITENING_ORDER,
             validation_share: float = VALIDATION_SHARE) -> IdentificationResult:
    """Identifies θ of the rig's cylinder from excitation logs (ehservo-rt's telemetry CSV) and writes into
    out_dir `identified.toml` (the rig's scenario with the identified plant, box and initial θ̂),
    `identification.json` and `report.md` with its figures; all staged and moved into place only when complete.
    The last log (or, with one, its last `validation_share` of rows) is held out for the replay. Raises LogError
    for an unusable log, ConfigError for an invalid rig file."""
    say = progress or (lambda message: None)
    rig_config = _core.load_rig(str(rig))
    scenario = rig_config.scenario.to_dict()
    model = eq.KnownModel.from_scenario(scenario)
    say(f"reading {len(logs)} log(s)")
    read = read_logs([Path(p) for p in logs])
    period = read[0].period_s
    options = dict(decimation=decimation, whitening_order=whitening_order)
    shortest = min_segment_rows(**options)
    training, validation, held_out = _split(read, validation_share, shortest)
    if not training:
        raise LogError(f"{', '.join(str(log.path) for log in read)}: no run of {shortest} usable rows one period "
                       f"apart to estimate from")
    say(f"estimating from {sum(map(len, training))} rows in {len(training)} run(s)")
    est = estimate(training, model, period, **options)

    names = eq.THETA_NAMES
    theta_hat, lower, upper = (est.column(a, names) for a in ("estimate", "lower", "upper"))
    flags = tuple(identified(t, lo, hi, True) and trusted(fit.lag1_whitened, fit.condition_number)
                  for (fit, _), t, lo, hi in zip(map(est.parameter, names), theta_hat, lower, upper))
    box = scenario["parameter_box"]
    prior_min, prior_max = np.asarray(box["theta_min"], float), np.asarray(box["theta_max"], float)
    prior = (prior_min + prior_max) / 2
    theta = np.where(flags, theta_hat, prior)
    theta_min, theta_max = parameter_box(theta_hat, lower, upper, flags, prior_min, prior_max, widen_factor,
                                         relative_floor)
    nuisance = _nuisance(est)

    say(f"replaying {held_out}")
    params = dict(zip(names, theta)) | nuisance_used(nuisance, scenario, model.mass_kg, theta[1])
    traces = eq.replay(validation, model, params, period) if validation else np.empty((0, 7))
    fits = {c: _fit_percent(traces[:, i], traces[:, i + 1]) if len(traces) else float("nan")
            for c, i in eq.REPLAYED.items()}
    say("estimating on prefixes of the data")
    prefixes = []
    for share in PREFIXES:
        part = [s for s in prefix(training, share) if len(s) >= shortest]
        if part:
            prefixes.append((float(share), estimate(part, model, period, **options)))

    result = IdentificationResult(theta, theta_hat, est.column("standard_error", names), lower, upper, flags,
                                  theta_min, theta_max, prior, nuisance, est, fits, held_out, prefixes)
    say(f"writing {out_dir}")
    files = outputs.write(Path(out_dir), result, rig_config, read, training, traces, period, model,
                          widen_factor=widen_factor, relative_floor=relative_floor, **options)
    return dataclasses.replace(result, files=tuple(files))
