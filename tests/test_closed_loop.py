"""Closed-loop behaviour of the paper's cases, through the bindings."""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest

import ehservo
from ehservo import TRACE_CHANNELS

C = {name: i for i, name in enumerate(TRACE_CHANNELS)}
THETA = slice(C["theta1_hat"], C["theta4_hat"] + 1)


def run(case, controller, overrides=None):
    config = ehservo.load_case(case, overrides)
    result = ehservo.simulate(config, controller)
    assert not result.diverged, f"case {case} {controller} diverged at {result.diverged_at_s} s"
    return config, result


def window_errors(config, result):
    trace = result.trace
    keep = trace[:, C["t_s"]] >= config.duration_s - config.metrics_window_s
    return trace[keep, C["e_m"]]


def max_and_rms(config, result):
    e = window_errors(config, result)
    return float(np.max(np.abs(e))), float(np.sqrt(np.mean(e**2)))


def paper_controllers(case):
    """The paper's C1… of a case (the PID baseline is ours, not the paper's)."""
    return [k for k in ehservo.load_case(case).controller_keys if k.startswith("C")]


@pytest.mark.parametrize("case", [1, 2])
def test_barrier_transformation_keeps_error_inside_funnel(case):
    config, result = run(case, "C1", {"controllers.C1.error_transformation": "barrier"})
    trace = result.trace
    e, rho = trace[:, C["e_m"]], trace[:, C["rho_m"]]
    assert result.funnel_clips == 0
    assert np.all(np.abs(e) < rho), f"|e| reached ρ at t = {trace[np.abs(e) >= rho, 0][:5]}"


@pytest.mark.parametrize("case", [1, 2])
def test_ppnarc_ranks_first_on_max_error_and_the_networks_on_rms_error(case):
    # Under the paper profile the paper's ranking holds on max |e| in both cases and on RMS e in Case 1;
    # in Case 2 ARC+ESO+NN (C2, networks too) edges C1 on RMS e (README: a prediction, reported as it came).
    scores = {k: max_and_rms(*run(case, k)) for k in paper_controllers(case) + ["PID"]}
    best_max = min(scores, key=lambda k: scores[k][0])
    best_rms = min(scores, key=lambda k: scores[k][1])
    assert best_max == "C1", scores
    assert best_rms == ("C1" if case == 1 else "C2"), scores


def test_networks_improve_on_pparc_several_fold_in_case_2():
    c1 = max_and_rms(*run(2, "C1"))
    pparc = max_and_rms(*run(2, "C3"))
    assert pparc[0] / c1[0] > 3
    assert pparc[1] / c1[1] > 3


@pytest.mark.parametrize(("case", "pprc"), [(1, "C3"), (2, "C4")])
def test_pprc_has_no_estimation(case, pprc):
    config, result = run(case, pprc)
    theta0 = np.array(config.to_dict()["controllers"][pprc]["initial_theta"])
    assert np.all(result.trace[:, THETA] == theta0)


@pytest.mark.parametrize("case", [1, 2, 3])
def test_projection_keeps_estimates_in_box_and_never_moves_them_outward(case):
    config, result = run(case, "C1")
    theta = result.trace[:, THETA]
    lo, hi = config.theta_min, config.theta_max
    distance = np.maximum(lo - theta, 0) + np.maximum(theta - hi, 0)  # to the box, per component
    assert np.all(np.diff(distance, axis=0) <= 0), "an estimate moved away from the box"
    inside = distance == 0
    # Once inside, always inside: no True followed by False along time.
    assert not np.any(inside[:-1] & ~inside[1:])
    assert np.any(np.diff(theta, axis=0) != 0), "estimates never moved"


def test_estimates_outside_box_are_projected_when_asked():
    config, result = run(1, "C1", {"controllers.C1.project_initial_theta": True})
    theta = result.trace[:, THETA]
    assert np.all((theta >= config.theta_min) & (theta <= config.theta_max))


# Loops whose metrics are smooth functions of the integration: Case 2's C2
# and Case 3's C1 move by a few per cent under any round-off-level change
# (C2's error comes in bursts after each velocity reversal, Case 3's C1
# starts with the valve chattering in saturation), so they cannot show the
# truncation error; C2's max |e| moves by 22 % when the period halves.
SMOOTH_LOOPS = [(1, "C1"), (1, "C2"), (1, "C3"), (1, "PID"), (2, "C1"), (2, "C3"), (2, "C4"), (2, "PID"), (3, "PID")]


def test_halving_the_step_changes_case_2_metrics_by_less_than_5_percent():
    # Both the controller period and the plant's RK4 step halve.
    for controller in [c for case, c in SMOOTH_LOOPS if case == 2 and c.startswith("C")]:
        base = max_and_rms(*run(2, controller))
        fine = max_and_rms(*run(2, controller, {"simulation.controller_period_s": 5e-5}))
        for b, f in zip(base, fine):
            assert abs(f - b) / b < 0.05, (controller, base, fine)


@pytest.mark.parametrize("case,controller", SMOOTH_LOOPS)
def test_one_rk4_step_per_period_is_converged(case, controller):
    # The shipped cases integrate the plant with one RK4 step per 100 µs
    # period; eight steps move max and RMS |e| by a truncation error of the
    # order 1e-10, and the fourth order shows: two steps are 16× closer.
    assert ehservo.load_case(case).to_dict()["simulation"]["plant_substeps"] == 1
    fine = max_and_rms(*run(case, controller, {"simulation.plant_substeps": 8}))
    for n, bound in ((1, 1e-9), (2, 1e-9 / 8)):
        got = max_and_rms(*run(case, controller, {"simulation.plant_substeps": n}))
        for g, f in zip(got, fine):
            assert abs(g - f) / f < bound, (n, got, fine)


@pytest.mark.parametrize("case", [1, 3])
def test_two_runs_are_bit_identical(case):
    config = ehservo.load_case(case)
    a = ehservo.simulate(config, "C1").trace
    b = ehservo.simulate(config, "C1").trace
    assert a.tobytes() == b.tobytes()


def test_concurrent_runs_release_the_gil_and_match_sequential_runs():
    config = ehservo.load_case(2)
    keys = paper_controllers(2)
    sequential = {k: ehservo.simulate(config, k).trace.copy() for k in keys}
    concurrent = {}

    def work(key):
        concurrent[key] = ehservo.simulate(config, key).trace.copy()

    threads = [threading.Thread(target=work, args=(k,)) for k in keys]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in keys:
        assert sequential[k].tobytes() == concurrent[k].tobytes()


def test_case_3_noise_is_on_the_measurement_only():
    config, result = run(3, "C1")
    trace = result.trace
    noise = trace[:, C["x1_measured_m"]] - trace[:, C["x1_m"]]
    d = config.to_dict()["plant"]["position_noise"]
    sigma = np.sqrt(d["power_m2_s"] / d["sample_time_s"])
    assert 0.9 * sigma < np.std(noise) < 1.1 * sigma  # 1e5 samples: the std is within ±1 %
    assert np.all(np.abs(trace[:, C["u_valve"]]) <= 10.0)  # the ±10 V saturation block


def test_held_cylinder_stays_put_with_pressures_in_range():
    off = {
        "plant.internal_leakage_m3_per_s_pa": 0.0,
        "plant.unmodelled.external_leakage_1_m3_per_s_pa": 0.0,
        "plant.unmodelled.external_leakage_2_m3_per_s_pa": 0.0,
        "plant.unmodelled.load_spring_n_per_m": 0.0,
        "disturbances.d1_m_s2.amplitude": 0.0,
        "disturbances.d2_m_s3.amplitude": 0.0,
    }
    config = ehservo.load_case(2, off)
    d = config.to_dict()
    s0 = d["initial_state"]
    a1, a2 = d["plant"]["area_a1_m2"], d["plant"]["area_a2_m2"]
    p1 = s0["p1_pa"]
    state0 = np.array([s0["position_m"], 0.0, p1, a1 * p1 / a2, 0.0, 0.0])  # A1·p1 = A2·p2
    plant = ehservo.AsymmetricCylinder(config)
    state = plant.step(state0, u=0.0, t_s=0.0, h_s=10.0, substeps=100_000)
    assert abs(state[0] - state0[0]) < 1e-12
    assert abs(state[1]) < 1e-12
    pr, ps = d["plant"]["return_pressure_pa"], d["plant"]["supply_pressure_pa"]
    assert pr <= state[2] <= ps and pr <= state[3] <= ps


def test_stand_alone_controller_matches_the_simulator():
    """The bound controller object is the same code the simulator runs."""
    config, result = run(2, "C1")
    trace = result.trace
    controller = ehservo.make_controller(config, "C1")
    references = ehservo.reference_samples(config)
    assert references.shape == (trace.shape[0], 4)
    np.testing.assert_array_equal(references[:, 0], trace[:, C["x1d_m"]])
    for k in range(2000):
        row = trace[k]
        t = row[C["t_s"]]
        reference = references[k]
        # The grid agrees with a fresh evaluation to the rounding of ωt.
        assert np.allclose(reference, ehservo.reference_at(config, t), rtol=0, atol=1e-14)
        measurement = [row[C["x1_measured_m"]], row[C["x2_m_s"]], row[C["p1_pa"]], row[C["p2_pa"]]]
        u = controller.update(t_s=t, reference=reference, measurement=measurement)
        assert u == row[C["u"]]


def test_realistic_rig_example_runs_clean():
    from ehservo.scenarios import config_root

    config, result = run(config_root() / "realistic.toml", "C1")
    trace = result.trace
    assert np.max(np.abs(trace[:, C["u"]])) <= 10.0
    e = window_errors(config, result)
    rho_inf = config.to_dict()["controllers"]["C1"]["performance"]["rho_inf_m"]
    assert np.max(np.abs(e)) < rho_inf


def test_study_command_writes_its_tables(tmp_path, capsys):
    from ehservo.cli import main

    assert main(["study", "--plants", "4", "--out", str(tmp_path)]) == 0
    said = capsys.readouterr().out  # no terminal: each study's end line, with its steps (ehservo.progress)
    for name in ("funnel", "networks", "initial_estimates", "margin"):
        assert re.search(rf"(?m)^study: {name}: (\d+)/\1 steps \(100 %\), in ", said), said
    text = (tmp_path / "study.md").read_text()
    for heading in ("Funnel-violation share", "What the networks add", "Initial estimates", "Sampled-loop margin",
                    "Robustness over 4 plants"):
        assert heading in text
    assert text.count("| paper gains, 10 kHz, no delay |") == 1 and "| tuned, 1 kHz, 1 period of delay |" in text
    assert "| tuned, 1 kHz, 1 period of delay, the box wrong: θ drawn up to 30 % of its width beyond it |" in text
    robustness = text.split("Robustness over 4 plants", 1)[1]
    # the window as the runs that did not diverge have it (the paper gains' rows diverge on every plant)
    assert "max |e| over the metrics window [5, 10) s of each run" in robustness.split("\n\n")[1]
    elsewhere = [line for line in text.splitlines() if "Case 2's tuned gains" in line]
    assert [line.split(",")[0] for line in elsewhere] == ["| Case 1", "| the realistic rig"]
    assert elsewhere[1].split(" | ")[2] == ""  # the realistic rig has no PPARC: an empty cell, not another's
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.json", "study.md"]
