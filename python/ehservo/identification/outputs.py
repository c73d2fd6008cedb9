"""What identify() writes: identified.toml, identification.json, report.md and its figures, staged in out_dir and
moved into place only when all are complete and the scenario loads."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from scipy import signal

import ehservo
from ehservo import theta
from ehservo.figures import THETA_LABELS, new_figure, save_figure
from ehservo.staging import staged
from ehservo.identification import equations as eq
from ehservo.identification import rules
from ehservo.identification.least_squares import INTEGRATOR_CORNER
from ehservo.scenarios import toml_document

UNITS = {"theta1": "1/s", "theta2": "Pa/kg", "theta3": "m³/(s·kg)", "theta4": "m^(5/2)/(kg^(1/2)·s²) per u",
         "quadratic_drag_per_kg": "1/m", "spring_per_kg": "1/s²", "constant_force_per_kg": "m/s²",
         "external_leakage_1": "m³/(s·kg)", "external_leakage_2": "m³/(s·kg)"}


def identified_scenario(scenario: dict, result, model: eq.KnownModel) -> dict:
    """The rig's scenario (a to_dict()) with the identified plant: the controller's known geometry, βe = θ2·m,
    b = θ1·m, Ci = θ3/θ2, kq = θ4/θ2 and the identified unmodelled terms; the parameter box; θ̂ as every
    controller's initial_theta."""
    th, m = result.theta, model.mass_kg
    plant = scenario["plant"]
    plant.update({f.name: getattr(model, f.name) for f in fields(model)})
    plant.update(theta.physical(th, m))
    plant["unmodelled"] = rules.unmodelled(result.nuisance, scenario, m, th[1])
    scenario["parameter_box"] = {"theta_min": result.theta_min.tolist(), "theta_max": result.theta_max.tolist()}
    for spec in scenario["controllers"].values():
        if "initial_theta" in spec:
            spec["initial_theta"] = th.tolist()
    return scenario


def _json_ready(value):
    """numpy arrays and scalars as lists and floats; NaN and infinity (an undetermined parameter) as null."""
    if isinstance(value, Mapping):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def summary(result, logs, training, period_s: float, model: eq.KnownModel, *, widen_factor: float,
            relative_floor: float, decimation: int, whitening_order: int) -> dict:
    """identification.json's content."""
    est = result.estimate
    names = eq.THETA_NAMES
    correlation = np.eye(4)
    chamber = [est.chambers.names.index(n) for n in names[1:]]
    correlation[1:, 1:] = est.chambers.correlation[np.ix_(chamber, chamber)]  # θ1 is a problem of its own
    fits = {"mechanics": est.mechanics, "chambers": est.chambers}
    return _json_ready({
        "theta_names": names,
        "theta": [t if ok else None for t, ok in zip(result.theta_estimate, result.identified)],
        "identified": result.identified,
        "theta_written": result.theta,
        "theta_prior": result.theta_prior,
        "theta_estimate": result.theta_estimate,
        "standard_error": result.standard_error,
        "interval_95": {"lower": result.lower, "upper": result.upper},
        "correlation": correlation,
        "condition_number": {k: f.condition_number for k, f in fits.items()},
        "residual_lag1": {"filtered": est.mechanics.lag1_filtered | est.chambers.lag1_filtered,
                          "whitened": est.mechanics.lag1_whitened | est.chambers.lag1_whitened},
        "problems": {k: {"names": f.names, "estimate": f.estimate, "standard_error": f.standard_error,
                         "correlation": f.correlation, "rows": f.rows} for k, f in fits.items()},
        "nuisance": {name: {"estimate": n.estimate, "standard_error": n.standard_error,
                            "interval_95": [n.lower, n.upper], "identified": n.identified, "unit": UNITS[name]}
                     for name, n in result.nuisance.items()},
        "parameter_box": {"theta_min": result.theta_min, "theta_max": result.theta_max,
                          "from_prior": [not ok for ok in result.identified], "widen_factor": widen_factor,
                          "relative_floor": relative_floor},
        "validation_fit_percent": result.validation_fit_percent,
        "validation": result.validation_source,
        "samples_used": {"rows": est.rows, "runs": len(training), "mechanics_rows": est.mechanics.rows,
                         "chamber_rows": est.chambers.rows},
        "method": {"period_s": period_s, "cutoff_hz": 1 / (2 * decimation * period_s), "decimation": decimation,
                   "integrator_corner_hz": INTEGRATOR_CORNER / period_s,
                   "whitening_order": whitening_order,
                   "hydraulic_natural_frequency_hz": model.hydraulic_natural_frequency_hz(result.theta[1])},
        "logs": [{"path": str(log.path), "rows": log.rows, "usable_rows": log.usable_rows,
                  "runs": len(log.segments), "period_s": log.period_s} for log in logs],
    })


REPLAY_SHOWN_S = 2.0  # the replay's first seconds, where single cycles of the hydraulic mode can be seen


def _replay_figures(staging: Path, traces: np.ndarray) -> list[str]:
    """replay.png (the first REPLAY_SHOWN_S of the held-out data) and residuals.png (all of it)."""
    if not len(traces):
        return []
    channels = (("p1 (MPa)", eq.REPLAYED["p1_pa"], 1e-6), ("p2 (MPa)", eq.REPLAYED["p2_pa"], 1e-6),
                ("v (mm/s)", eq.REPLAYED["x2_m_s"], 1e3))
    shown = traces[traces[:, 0] < traces[0, 0] + REPLAY_SHOWN_S]
    names = []
    for stem, title in (("replay", f"held-out data, first {REPLAY_SHOWN_S:g} s: measured and replayed"),
                        ("residuals", "held-out data: measured − replayed")):
        fig, axes = new_figure(3, 1, height=2.4, sharex=True)
        for ax, (label, i, unit) in zip(axes[:, 0], channels):
            if stem == "replay":
                ax.plot(shown[:, 0], shown[:, i] * unit, lw=0.8, label="measured")
                ax.plot(shown[:, 0], shown[:, i + 1] * unit, lw=0.8, label="replayed")
            else:
                ax.plot(traces[:, 0], (traces[:, i] - traces[:, i + 1]) * unit, lw=0.6)
            ax.set_ylabel(label)
            ax.grid(True, linewidth=0.4, alpha=0.6)
        axes[0, 0].set_title(title)
        if stem == "replay":
            axes[0, 0].legend(loc="upper right")
        axes[-1, 0].set_xlabel("t_run (s)")
        save_figure(fig, staging / f"{stem}.png")
        names.append(f"{stem}.png")
    return names


def _spectrum_figure(staging: Path, training, period_s: float, cutoff_hz: float, mode_hz: float) -> str:
    """Welch's estimate of the held opening's spectrum, averaged over the runs (weighted by length)."""
    per_segment = min(1024, min(len(s) for s in training))
    spectra = [signal.welch(s.spool, fs=1 / period_s, nperseg=per_segment) for s in training]
    weights = np.array([len(s) for s in training], float)
    freq = spectra[0][0]
    power = np.average([p for _, p in spectra], axis=0, weights=weights)
    fig, axes = new_figure()
    ax = axes[0, 0]
    ax.loglog(freq[1:], power[1:], lw=0.8)
    ax.axvline(cutoff_hz, color="0.4", ls="--", lw=1, label=f"filter cutoff {cutoff_hz:.0f} Hz")
    ax.axvline(mode_hz, color="tab:red", ls=":", lw=1.2, label=f"hydraulic mode {mode_hz:.0f} Hz (θ̂2)")
    ax.set(xlabel="frequency (Hz)", ylabel="PSD of spool (u²/Hz)", title="excitation: the held opening")
    ax.legend()
    ax.grid(True, which="both", linewidth=0.4, alpha=0.6)
    save_figure(fig, staging / "spectrum.png")
    return "spectrum.png"


def _prefix_figure(staging: Path, result) -> str:
    shares = np.array([s for s, _ in result.prefixes]) * 100
    fig, axes = new_figure(4, 1, height=2.0, sharex=True)
    for i, ax in enumerate(axes[:, 0]):
        est, lo, hi = (np.array([e.column(a, eq.THETA_NAMES)[i] for _, e in result.prefixes])
                       for a in ("estimate", "lower", "upper"))
        ax.fill_between(shares, lo, hi, alpha=0.3, label="95 % interval")
        ax.plot(shares, est, "o-", ms=3, label="estimate")
        ax.set_ylabel(f"{THETA_LABELS[i][0]}\n({THETA_LABELS[i][1]})", fontsize=8)
        ax.grid(True, linewidth=0.4, alpha=0.6)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[0, 0].set_title("estimates against the share of the estimation data used")
    axes[-1, 0].set_xlabel("share of the estimation rows (%)")
    save_figure(fig, staging / "prefixes.png")
    return "prefixes.png"


def _g(value) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.6g}"


def report_markdown(doc: dict, result, figures: Sequence[str]) -> str:
    """report.md: the logs, the estimates with their intervals and what was written, the nuisance terms, the
    checks (condition, whiteness, validation) and the figures."""
    method = doc["method"]
    logs = ", ".join(f"`{Path(log['path']).name}` ({log['usable_rows']} of {log['rows']} rows usable, {log['runs']} "
                     f"run(s))" for log in doc["logs"])
    lines = ["# Identification of θ", "",
             f"Logs: {logs}. Estimated from {doc['samples_used']['rows']} rows; held out for the replay: "
             f"{doc['validation']}.", "",
             f"Method (docs/identification.md): each equation integrated over every period (four-point rule), both "
             f"sides through the same filter (a {method['integrator_corner_hz']:g} Hz first-order and a "
             f"{method['cutoff_hz']:g} Hz 4th-order Butterworth low-pass), every {method['decimation']}th row kept, "
             f"the residual whitened by a vector AR({method['whitening_order']}) filter; hydraulic mode at θ̂2: "
             f"{method['hydraulic_natural_frequency_hz']:.1f} Hz.", "",
             "| | estimate | standard error | 95 % interval | identified | written | box |",
             "|---|---|---|---|---|---|---|"]
    for i, name in enumerate(eq.THETA_NAMES):
        lines.append(f"| {name} ({UNITS[name]}) | {_g(result.theta_estimate[i])} | {_g(result.standard_error[i])} | "
                     f"[{_g(result.lower[i])}, {_g(result.upper[i])}] | {'yes' if result.identified[i] else 'NO'} | "
                     f"{_g(result.theta[i])} | [{_g(result.theta_min[i])}, {_g(result.theta_max[i])}] |")
    missing = result.not_identified
    lines.append("")
    if missing:
        lines += [f"**Not identified: {', '.join(missing)}.** The data do not determine them (0 inside the 95 % "
                  f"interval, or a half-width above {rules.MAX_RELATIVE_HALF_WIDTH * 100:g} % of the estimate): "
                  "identified.toml holds the prior's value (the centre of the rig scenario's box) and the prior's "
                  "box for them, not the estimate.", ""]
    box = doc["parameter_box"]
    lines += [f"Box of an identified θ_i: θ̂ ∓ max({box['widen_factor']:g} × the 95 % half-width, "
              f"{box['relative_floor'] * 100:g} % of θ̂), θ1, θ3 clipped at 0, θ2, θ4 at {rules.POSITIVE_FLOOR:g} θ̂.",
              "", "## Nuisance terms", "", "| | estimate | standard error | 95 % interval | identified |",
              "|---|---|---|---|---|"]
    for name, n in doc["nuisance"].items():
        lo, hi = n["interval_95"]
        lines.append(f"| {name} ({n['unit']}) | {_g(n['estimate'])} | {_g(n['standard_error'])} | "
                     f"[{_g(lo)}, {_g(hi)}] | {'yes' if n['identified'] else 'no'} |")
    lag = doc["residual_lag1"]
    lines += ["", "Identified terms go to [plant.unmodelled] (drag ×m, spring ×m, leakage ÷θ2); the others keep the "
              "scenario's value. The constant force has no key there and is reported only.", "", "## Checks", "",
              f"- Condition number of the column-scaled matrix: mechanics {_g(doc['condition_number']['mechanics'])},"
              f" chambers {_g(doc['condition_number']['chambers'])}.",
              "- Residual lag-1 autocorrelation, filtered → whitened: "
              + ", ".join(f"{k} {_g(lag['filtered'][k])} → {_g(lag['whitened'][k])}" for k in lag["filtered"]) + ".",
              "- Replay of the held-out data (fit %, 100·(1 − ‖y − ŷ‖/‖y − ȳ‖)): "
              + ", ".join(f"{k} {_g(v)}" for k, v in doc["validation_fit_percent"].items())
              + ". The chambers are driven by the measured x, v and opening, the mechanics by the measured "
              "pressures: a free run from the opening alone would drift, position being an integrator."]
    loose = [f"{k} ({_g(v)})" for k, v in lag["whitened"].items() if abs(v) > rules.WHITENESS_LIMIT]
    if loose:
        lines.append(f"- **Not white after the whitening: {', '.join(loose)}.** The model misses something the data "
                     "hold (a disturbance, friction), or the log carries no sensor noise: the standard errors and "
                     "intervals of that problem do not hold.")
    lines.append("")
    lines += [f"![{f[:-4]}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def write(out_dir: Path, result, rig_config, logs, training, traces: np.ndarray, period_s: float,
          model: eq.KnownModel, **method) -> list[Path]:
    """Writes identified.toml (loaded back before it moves), identification.json, report.md and the figures into
    out_dir; returns the files written."""
    scenario = rig_config.scenario
    missing = result.not_identified
    header = (f"{scenario.name} with its plant, parameter box and initial θ̂ identified by ehservo.identification "
              f"(ehservo {ehservo.__version__}) from {', '.join(log.path.name for log in logs)}.\n"
              + (f"Not identified, from the prior: {', '.join(missing)}.\n" if missing else "")
              + f"Source: {scenario.source}")
    doc = summary(result, logs, training, period_s, model, **method)
    with staged(out_dir) as (staging, written):
        path = staging / "identified.toml"
        path.write_text(toml_document(identified_scenario(scenario.to_dict(), result, model), header),
                        encoding="utf-8")
        ehservo.load_case(path)
        (staging / "identification.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        figures = _replay_figures(staging, traces)
        figures.append(_spectrum_figure(staging, training, period_s, doc["method"]["cutoff_hz"],
                                        doc["method"]["hydraulic_natural_frequency_hz"]))
        figures.append(_prefix_figure(staging, result))
        (staging / "report.md").write_text(report_markdown(doc, result, figures), encoding="utf-8")
    return written
