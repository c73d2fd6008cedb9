"""Offline identification of θ (ehservo.identification) from logs of the real plant: θ1, θ2, θ4 within 10 % on
plants inside and beyond Table 2's box, with the written box holding the true θ; without noise, θ to the method's
own error; the 95 % intervals of θ1 … θ4 covering the truth at their nominal rate; a hold without excitation
identifying nothing and writing the prior; bad logs refused with the file named; a failure leaving nothing behind."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ehservo
from ehservo import identification
from ehservo.identification import equations, outputs, rules
from ehservo.identification.synthetic import (NOISE, PERIOD_S, RIG_SCENARIO, excitation_log,
                                              plant_overrides)
from ehservo.scenarios import config_root

RIG = config_root() / "rig" / "rig.toml"


def load_json(out_dir):
    return json.loads((out_dir / "identification.json").read_text(encoding="utf-8"))


# Table 2's box: θ1 1.3-1.7, θ2 1.7e6-2.5e6, θ3 1e-5-1.8e-5, θ4 0.12-0.28.
PLANTS = {
    "nominal, inside the box": ({}, 0.3),
    # θ = [1.0, 1.3e6, 3.9e-5, 0.104]: θ1, θ2, θ4 below the box, θ3 above; the weaker valve gets a larger command.
    "beyond the box, low": (plant_overrides(1.3e8, 0.8e-7, 100.0, 3e-11), 0.4),
    # θ = [2.5, 3.2e6, 6.4e-6, 0.384]: θ1, θ2, θ4 above the box, θ3 below.
    "beyond the box, high": (plant_overrides(3.2e8, 1.2e-7, 250.0, 2e-12), 0.3),
}


@pytest.mark.parametrize("plant", PLANTS)
def test_theta_within_10_percent_and_the_box_holds_it(plant, tmp_path):
    overrides, rms = PLANTS[plant]
    if plant.startswith("nominal"):  # one log, split by a fault: two runs, the last 25 % held out
        logs = [tmp_path / "excite.csv"]
        truth = excitation_log(logs[0], overrides, 1, seconds=40.0, rms=rms, fault_rows=range(12000, 12050))
    else:  # two logs: the last held out
        logs = [tmp_path / "excite_1.csv", tmp_path / "excite_2.csv"]
        truth = excitation_log(logs[0], overrides, 2, seconds=30.0, rms=rms)
        excitation_log(logs[1], overrides, 3, seconds=10.0, rms=rms)
    out = tmp_path / "out"
    messages = []
    result = identification.identify(logs, RIG, out, progress=messages.append)

    assert all(result.identified), result.identified
    error = np.abs(result.theta / truth - 1)
    assert error[[0, 1, 3]].max() < 0.10, error
    assert np.all(result.theta_min <= truth) and np.all(truth <= result.theta_max), (result.theta_min, truth)
    # The box is at least the relative floor wide about θ̂, and θ̂ inside it.
    half = np.minimum(result.theta - result.theta_min, result.theta_max - result.theta)
    assert np.all(half >= 0.25 * result.theta * (1 - 1e-12))
    assert messages and any("writing" in m for m in messages)

    written = ehservo.load_case(out / "identified.toml")
    np.testing.assert_allclose(written.theta_true, result.theta, rtol=1e-9)
    np.testing.assert_allclose(written.theta_min, result.theta_min, rtol=1e-12)
    for key, spec in written.to_dict()["controllers"].items():
        if "initial_theta" in spec:
            np.testing.assert_allclose(spec["initial_theta"], result.theta, rtol=1e-12, err_msg=key)
    unmodelled = written.to_dict()["plant"]["unmodelled"]
    assert unmodelled["quadratic_drag_n_s2_per_m2"] == pytest.approx(5000.0, rel=0.1)
    assert unmodelled["external_leakage_1_m3_per_s_pa"] == pytest.approx(1e-12, rel=0.1)

    doc = load_json(out)
    assert doc["theta"] == pytest.approx(result.theta.tolist())
    assert doc["identified"] == [True] * 4
    assert {"standard_error", "interval_95", "correlation", "condition_number", "validation_fit_percent",
            "nuisance", "samples_used", "logs"} <= set(doc)
    assert min(doc["validation_fit_percent"].values()) > 90
    assert max(abs(v) for v in doc["residual_lag1"]["whitened"].values()) < 0.1
    assert doc["logs"][0]["runs"] == (2 if plant.startswith("nominal") else 1)
    assert doc["validation"].startswith("the last 25 %" if len(logs) == 1 else "the last log")
    report = (out / "report.md").read_text(encoding="utf-8")
    for figure in ("replay.png", "residuals.png", "spectrum.png", "prefixes.png"):
        assert f"]({figure})" in report and (out / figure).stat().st_size > 0
    assert not list(out.glob(".ehservo-staging-*"))


@pytest.mark.parametrize("plant", ["nominal, inside the box", "beyond the box, low"])
def test_without_noise_the_estimate_is_the_plants_theta(plant, tmp_path):
    # Without sensor noise what is left is the method's own error: the four-point rule, the slope steps of the held
    # opening, the filters: here at most 0.07 % in θ1 and 0.004 % in θ3. The plain trapezoid leaves θ1 0.7-1.5 %
    # and θ3 0.12-0.27 % off, the slope steps uncorrected θ1 0.2-0.5 %.
    overrides, rms = PLANTS[plant]
    path = tmp_path / "clean.csv"
    truth = excitation_log(path, overrides, 6, seconds=5.0, rms=rms, noise=dict.fromkeys(NOISE, 0.0))
    log = identification.read_log(path)
    known = equations.KnownModel.from_scenario(ehservo.load_case(RIG_SCENARIO).to_dict())
    theta = identification.estimate(log.segments, known, log.period_s).column("estimate", equations.THETA_NAMES)
    assert np.all(np.abs(theta / truth - 1) < [1.5e-3, 1e-4, 5e-4, 1e-4]), theta / truth - 1


def test_the_not_identified_rule_and_the_box_rule():
    assert rules.identified(1.0, 0.6, 1.4, True)
    assert not rules.identified(1.0, 0.45, 1.55, True)  # half-width 55 % of the estimate
    assert not rules.identified(1.0, -0.1, 2.1, True)  # 0 inside the interval
    assert not rules.identified(-1.0, -1.2, -0.8, True)  # a negative drag or leakage
    assert rules.identified(-1.0, -1.2, -0.8, False)  # a spring may pull either way
    assert not rules.identified(1.0, -np.inf, np.inf, True)  # undetermined
    theta = np.array([1.0, 2e6, 1e-5, 0.2])
    half95 = np.array([0.05, 1e5, 8e-6, 0.01])
    prior = (np.array([1.3, 1.7e6, 1e-5, 0.12]), np.array([1.7, 2.5e6, 1.8e-5, 0.28]))
    low, high = rules.parameter_box(theta, theta - half95, theta + half95, [True, True, True, False], *prior,
                                    widen_factor=3.0, relative_floor=0.25)
    np.testing.assert_allclose(low, [0.75, 1.5e6, 0.0, 0.12])  # floor, 3 × half-width, clipped at 0, the prior
    np.testing.assert_allclose(high, [1.25, 2.5e6, 3.4e-5, 0.28])
    low, _ = rules.parameter_box(theta, 0.2 * theta, 1.8 * theta, [True] * 4, *prior, widen_factor=3.0,
                                 relative_floor=0.25)
    np.testing.assert_allclose(low, [0.0, 2e5, 0.0, 0.02])  # θ2, θ4 kept at a tenth of θ̂ above 0


def test_the_95_percent_intervals_of_theta_cover_the_truth(tmp_path):
    # 60 short runs, each on a plant drawn from 0.6 to 1.6 times Table 1's βe, kq, b, Ci (inside and beyond the
    # box), with their own excitation and noise. If the intervals hold, the count covered is Binomial(60, 0.95):
    # mean 57, σ 1.7, and fewer than 51 (85 %) has probability 7e-4. Coverage alone cannot see intervals too wide
    # (60 of 60 has probability 5 %), so each θ_i's standardised errors (θ̂ − θ)/SE must also spread within
    # 0.7-1.3 (1 ± 3.3 of its sampling σ, 1/√120) about a mean within ±0.5 (±3.9 of 1/√60). A bias beyond the
    # noise (the valve's roots of x_v ≥ 0 used for x_v < 0, the left side left unfiltered) moves that mean by
    # several.
    rng = np.random.default_rng(11)
    known = equations.KnownModel.from_scenario(ehservo.load_case(RIG_SCENARIO).to_dict())
    z = []
    for seed in range(60):
        factors = np.exp(rng.uniform(np.log(0.6), np.log(1.6), 4))
        overrides = plant_overrides(2e8 * factors[0], 1e-7 * factors[1], 150.0 * factors[2], 7e-12 * factors[3])
        path = tmp_path / f"run_{seed}.csv"
        truth = excitation_log(path, overrides, 100 + seed, seconds=2.5, rms=0.3 / factors[1] ** 0.5)
        log = identification.read_log(path)
        est = identification.estimate(log.segments, known, log.period_s)
        names = ("theta1", "theta2", "theta3", "theta4")
        z.append((est.column("estimate", names) - truth) / est.column("standard_error", names))
    z = np.array(z)
    covered = (np.abs(z) < 1.96).mean(axis=0)
    assert np.all(covered >= 0.85), covered
    assert np.all((0.7 < z.std(axis=0)) & (z.std(axis=0) < 1.3)), z.std(axis=0)
    assert np.all(np.abs(z.mean(axis=0)) < 0.5), z.mean(axis=0)


def test_a_hold_without_excitation_identifies_nothing_and_writes_the_prior(tmp_path):
    log = tmp_path / "hold.csv"
    # 30 s of hold first: the start's pressures settle to the leakage's balance, which would excite θ4 otherwise.
    excitation_log(log, {}, 4, seconds=10.0, rms=0.0, settle_s=30.0)
    out = tmp_path / "out"
    result = identification.identify([log], RIG, out)

    assert result.identified == (False,) * 4
    prior = ehservo.load_case(RIG_SCENARIO)
    centre = (prior.theta_min + prior.theta_max) / 2
    np.testing.assert_allclose(result.theta, centre)
    doc = load_json(out)
    assert doc["theta"] == [None] * 4 and doc["identified"] == [False] * 4
    assert doc["parameter_box"]["from_prior"] == [True] * 4
    written = ehservo.load_case(out / "identified.toml")
    np.testing.assert_allclose(written.theta_min, prior.theta_min)
    np.testing.assert_allclose(written.theta_max, prior.theta_max)
    np.testing.assert_allclose(written.theta_true, centre, rtol=1e-9)
    np.testing.assert_allclose(written.to_dict()["controllers"]["C1"]["initial_theta"], centre)
    assert "**Not identified: theta1, theta2, theta3, theta4.**" in (out / "report.md").read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """A valid 3 s excitation log's text."""
    path = tmp_path_factory.mktemp("short") / "short.csv"
    excitation_log(path, {}, 5, seconds=3.0, rms=0.3)
    return path.read_text(encoding="utf-8")


def _rows(text):
    header, *rows = text.splitlines()
    return header, [r.split(",") for r in rows]


def _without_spool(text):
    header, rows = _rows(text)
    i = header.split(",").index("spool")
    return "\n".join([",".join(c for j, c in enumerate(header.split(",")) if j != i)]
                     + [",".join(c for j, c in enumerate(r) if j != i) for r in rows]) + "\n"


def _jittered(text):
    header, rows = _rows(text)
    for k, r in enumerate(rows):
        if k == 1500:
            r[1] = f"{float(r[1]) + 0.0004:.6f}"  # one sample 0.4 periods late
    return "\n".join([header] + [",".join(r) for r in rows]) + "\n"


def _with_nan(text):
    header, rows = _rows(text)
    rows[2000][header.split(",").index("p1_pa")] = "nan"
    return "\n".join([header] + [",".join(r) for r in rows]) + "\n"


@pytest.mark.parametrize("damage, message", [
    (_without_spool, "missing column(s) spool"),
    (lambda text: text.splitlines()[0] + "\n", "no rows after the header"),
    (lambda text: "", "empty file"),
    (lambda text: text.replace(",running,", ",safe,"), "no usable rows"),
    (_jittered, "not a whole number of periods"),
    (_with_nan, "p1_pa not finite"),
])
def test_a_bad_log_is_refused_naming_the_file(short_log, tmp_path, damage, message):
    path = tmp_path / "bad.csv"
    path.write_text(damage(short_log), encoding="utf-8")
    out = tmp_path / "out"
    with pytest.raises(identification.LogError) as error:
        identification.identify([path], RIG, out)
    assert str(path) in str(error.value) and message in str(error.value)
    assert not out.exists()


def test_a_fault_an_overrun_and_a_restart_split_a_run_and_the_logs_share_a_period(short_log, tmp_path):
    header, rows = _rows(short_log)
    columns = header.split(",")
    for r in rows[1000:1010]:
        r[columns.index("faults")] = "1"
    for r in rows[2490:2500]:
        r[columns.index("phase")] = "startup"
    for r in rows[2500:]:  # the node restarted: t_run_s from 0.1 s again
        r[1] = f"{float(r[1]) - 2.4:.6f}"
    del rows[2000]  # an overrun skipped one period: a gap of two
    path = tmp_path / "split.csv"
    path.write_text("\n".join([header] + [",".join(r) for r in rows]) + "\n", encoding="utf-8")
    log = identification.read_log(path)
    assert log.period_s == pytest.approx(PERIOD_S)
    # rows 500-999, 1010-1999, 2001-2489, 2500-3499 of the original (the first 500 are the settling hold)
    assert [len(s) for s in log.segments] == [500, 990, 489, 1000]
    slow = tmp_path / "slow.csv"
    slow.write_text("\n".join([header] + [",".join([f"{2 * float(r[0]):.6f}", f"{2 * float(r[1]):.6f}", *r[2:]])
                                          for r in rows]) + "\n", encoding="utf-8")
    with pytest.raises(identification.LogError, match=f"{slow}: period 0.002 s, but {path} has 0.001 s"):
        identification.read_logs([path, slow])


def test_a_failure_while_writing_leaves_the_output_as_it_was(short_log, tmp_path, monkeypatch):
    path = tmp_path / "short.csv"
    path.write_text(short_log, encoding="utf-8")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("before", encoding="utf-8")

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(outputs, "_prefix_figure", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        identification.identify([path], RIG, out)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_rows_whose_samples_came_late_are_left_out(tmp_path):
    # ehservo-rt marks a row fresh = 0 when a device's TPDO missed its SYNC (the row holds the last sample): such a
    # row must split the run, never enter the regression; garbage in it changes nothing.
    log = tmp_path / "late.csv"
    excitation_log(log, {}, 7, seconds=6.0, rms=0.3)
    reference = identification.identify([log], RIG, tmp_path / "reference")
    lines = log.read_text().splitlines()
    header = lines[0].split(",")
    fresh, x = header.index("fresh"), header.index("x1_m")
    for i in range(1500, len(lines), 997):
        fields = lines[i].split(",")
        fields[fresh], fields[x] = "0", "nan"
        lines[i] = ",".join(fields)
    log.write_text("\n".join(lines) + "\n")
    late = identification.identify([log], RIG, tmp_path / "late")
    assert late.identified[1] and late.identified[3]
    for i in (1, 3):
        assert late.theta[i] == pytest.approx(reference.theta[i], rel=2e-3)
