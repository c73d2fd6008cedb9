"""Monte Carlo: the C++ batch runner, the plants drawn from (seed, i) alone, the same table on 1 and 2 Dask
workers, `ehservo montecarlo` end to end, and every bad input refused before a run."""

from __future__ import annotations

import math

import numpy as np

import pytest

import ehservo
from ehservo import _core, cli
from ehservo.cluster import dask_client
from ehservo.robustness import plants as mc
from ehservo.robustness.report import read_parquet, statistics
from ehservo.robustness.runner import run_chunk, run_plants

CASE2 = ehservo.case_path(2)
# Short runs at 1 kHz keep the suite quick; the metrics window is the last 2 s.
FAST = {"simulation.duration_s": 4.0, "metrics.window_s": 2.0, "simulation.controller_period_s": 1e-3,
        "simulation.plant_substeps": 10}
KEYS = ["C3", "PID"]


def plant_set(seed=7, vary=mc.DEFAULT_VARY, margin=0.1, overrides=FAST, theta_margin=None) -> mc.PlantSet:
    return mc.PlantSet.of_scenario(CASE2, overrides, vary=vary, margin=margin, seed=seed, theta_margin=theta_margin)


# -- the batch runner --------------------------------------------------------------------------------------------

def test_run_batch_gives_what_simulate_gives_whatever_the_threads():
    configs = [ehservo.load_case(2, {**FAST, "plant.mass_kg": m}) for m in (90.0, 100.0, 110.0)]
    one = _core.run_batch(configs, ["C1", "C3", "PID"], 1)
    two = _core.run_batch(configs, ["C1", "C3", "PID"], 2)
    assert one == two
    for config, row in zip(configs, one):
        for key in ("C1", "C3", "PID"):
            assert row[key] == ehservo.simulate(config, key, trace=False).metrics


def test_run_batch_refuses_bad_arguments():
    config = ehservo.load_case(2, FAST)
    with pytest.raises(TypeError):
        _core.run_batch([None], ["C1"], 1)
    assert len(_core.run_batch([config], ["PID"], 10**6)) == 1  # at most one thread per run
    with pytest.raises(KeyError, match="no controller 'C9'"):
        _core.run_batch([config], ["C9"], 1)
    with pytest.raises(ValueError, match="threads must be at least 1"):
        _core.run_batch([config], ["C1"], 0)
    with pytest.raises(ValueError, match="no controller to run"):
        _core.run_batch([config], [], 1)


# -- the plants ----------------------------------------------------------------------------------------------------

def test_a_sample_depends_on_seed_and_index_alone():
    plants = plant_set()
    assert plants.draws(5) == plants.draws(5)
    assert plants.draws(5) != plants.draws(6)
    assert plant_set(seed=8).draws(5) != plants.draws(5)
    # One more quantity drawn changes none of the others.
    with_mass = plant_set(vary=mc.DEFAULT_VARY + ("mass",)).draws(5)
    assert {k: v for k, v in with_mass.items() if k != "plant.mass_kg"} == plants.draws(5)
    assert "plant.mass_kg" in with_mass


def test_every_draw_lies_in_its_widened_interval():
    plants = plant_set(vary=mc.NAMES, margin=0.2)
    d = plants.base().to_dict()
    bounds = {iv.key: iv.widened(0.0 if iv.integer else 0.2) for u in mc.UNCERTAINTIES for iv in u.intervals(d)}
    m, beta = d["plant"]["mass_kg"], d["plant"]["bulk_modulus_pa"]
    lo, hi = bounds["plant.viscous_friction_n_s_per_m"]
    box = d["parameter_box"]
    assert (lo, hi) == pytest.approx((m * box["theta_min"][0] - 0.2 * m * (box["theta_max"][0] - box["theta_min"][0]),
                                      m * box["theta_max"][0] + 0.2 * m * (box["theta_max"][0] - box["theta_min"][0])))
    w4 = box["theta_max"][3] - box["theta_min"][3]  # kq's interval at the nominal βe: m·θ4/βe over the widened box
    assert bounds["plant.valve_gain_kq"] == pytest.approx((m * (box["theta_min"][3] - 0.2 * w4) / beta,
                                                           m * (box["theta_max"][3] + 0.2 * w4) / beta))
    at_drawn_bulk = ("plant.internal_leakage_m3_per_s_pa", "plant.valve_gain_kq")  # θ3, θ4: see the next test
    for i in range(40):
        drawn = plants.draws(i, d)
        for key, (lo, hi) in bounds.items():
            if key not in at_drawn_bulk:
                assert lo <= drawn[key] <= hi, key
        assert drawn["plant.valve.spool_dynamics"] is True and drawn["plant.position_noise.enabled"] is True
        assert all(0 <= drawn[f"disturbances.{n}.phase_rad"] < 2 * math.pi for n in d["disturbances"])
        assert drawn["simulation.input_delay_periods"] in (0, 1)


def test_a_negative_disturbance_amplitude_is_drawn_about_itself_not_refused():
    # an amplitude is signed (the scenario takes -0.5): its interval is [1.5 a, 0.5 a], widened like any other
    plants = plant_set(overrides={**FAST, "disturbances.d1_m_s2.amplitude": -0.5})
    mc.check_plant_set(plants)
    w = 0.1 * 0.5
    drawn = [plants.draws(i)["disturbances.d1_m_s2.amplitude"] for i in range(50)]
    assert all(-0.75 - w <= a <= -0.25 + w for a in drawn) and min(drawn) < -0.5 < max(drawn)


def test_every_plants_theta_lies_in_the_widened_box_whatever_its_bulk_modulus():
    # θ3 = βe·Ci/m and θ4 = βe·kq/m: Ci and kq follow the sample's βe, so a soft oil with a low-gain valve
    # does not take θ4 out of the box the controllers are given (it did, by up to 28 %, when kq was drawn
    # at the nominal βe).
    margin = 0.1
    plants = plant_set(margin=margin)
    d = plants.base().to_dict()
    m = d["plant"]["mass_kg"]
    lo, hi = (np.array(d["parameter_box"][k]) for k in ("theta_min", "theta_max"))
    lo, hi = lo - margin * (hi - lo), hi + margin * (hi - lo)
    betas = []
    for i in range(300):
        drawn = plants.draws(i, d)
        beta = drawn["plant.bulk_modulus_pa"]
        betas.append(beta)
        theta = np.array([drawn["plant.viscous_friction_n_s_per_m"] / m, beta / m,
                          beta * drawn["plant.internal_leakage_m3_per_s_pa"] / m, beta * drawn["plant.valve_gain_kq"] / m])
        assert np.all((lo <= theta) & (theta <= hi)), (i, theta)
    # the oil did vary over the set: the box held across βe, not at one βe
    assert (max(betas) - min(betas)) / d["plant"]["bulk_modulus_pa"] > 0.3
    # Drawing βe as well changes Ci and kq, not their θ3 and θ4: one more quantity moves no other's θ
    without_oil = plant_set(vary=tuple(v for v in mc.DEFAULT_VARY if v != "bulk_modulus"), margin=margin)
    for i in range(5):
        a, b = plants.draws(i, d), without_oil.draws(i, d)
        assert a["plant.valve_gain_kq"] != b["plant.valve_gain_kq"]
        for key in ("plant.internal_leakage_m3_per_s_pa", "plant.valve_gain_kq"):
            assert a["plant.bulk_modulus_pa"] * a[key] == pytest.approx(d["plant"]["bulk_modulus_pa"] * b[key],
                                                                        rel=1e-12)
    # βe not drawn: the nominal one converts
    fixed_oil = plant_set(vary=("leakage", "valve_gain"), margin=margin)
    kq = fixed_oil.draws(3, d)["plant.valve_gain_kq"]
    assert lo[3] <= d["plant"]["bulk_modulus_pa"] * kq / m <= hi[3]


def test_a_theta_margin_widens_the_box_alone():
    d = plant_set().base().to_dict()
    lo, hi = (np.array(d["parameter_box"][k]) for k in ("theta_min", "theta_max"))
    wrong = plant_set(margin=0.1, theta_margin=0.3)
    assert wrong.margins() == "margin 0.1, θ's 0.3" and plant_set().margins() == "margin 0.1"
    m, nominal_spool = d["plant"]["mass_kg"], d["plant"]["valve"]["spool_natural_frequency_rad_s"]
    beyond, spools = [], []
    for i in range(300):
        drawn = wrong.draws(i, d)
        th = np.array([drawn["plant.viscous_friction_n_s_per_m"] / m, drawn["plant.bulk_modulus_pa"] / m,
                       drawn["plant.bulk_modulus_pa"] * drawn["plant.internal_leakage_m3_per_s_pa"] / m,
                       drawn["plant.bulk_modulus_pa"] * drawn["plant.valve_gain_kq"] / m])
        assert np.all((lo - 0.3 * (hi - lo) <= th) & (th <= hi + 0.3 * (hi - lo)))
        beyond.append(np.any((th < lo - 0.1 * (hi - lo)) | (th > hi + 0.1 * (hi - lo))))
        spools.append(drawn["plant.valve.spool_natural_frequency_rad_s"] / nominal_spool)
    assert np.mean(beyond) > 0.3  # θ does go beyond the 10 % …
    assert 0.4 <= min(spools) and max(spools) <= 1.6  # … while the spool keeps the set's own margin 0.1
    # and sample i's other draws are those of the set without it
    assert {k: v for k, v in wrong.draws(4, d).items() if "spool" in k or "noise" in k} == \
        {k: v for k, v in plant_set().draws(4, d).items() if "spool" in k or "noise" in k}


def test_a_drawn_period_keeps_the_plants_step():
    plants = plant_set(vary=("period",))
    drawn, config = plants.sample(3)
    sim = config.to_dict()["simulation"]
    assert sim["controller_period_s"] == drawn["simulation.controller_period_s"]
    assert sim["controller_period_s"] / sim["plant_substeps"] <= 1e-4 * (1 + 1e-9)


# -- the engine ------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tables():
    plants = plant_set()
    n = 20  # two chunks: 16 and 4
    with dask_client(workers=1) as client:
        one = run_plants(client, plants, n, KEYS)
    with dask_client(workers=2) as client:
        two = run_plants(client, plants, n, KEYS, threads=2)  # and two batch threads per task
    return plants, n, one, two


def test_the_same_seed_gives_the_same_table_on_1_and_2_workers(tables):
    plants, n, one, two = tables
    assert one == two
    assert [(r["sample"], r["controller"]) for r in one] == [(i, k) for i in range(n) for k in KEYS]
    # and the same as one chunk of everything, in this process: the chunking does not enter
    assert run_chunk(plants, list(range(n)), KEYS) == one


def test_the_plants_differ_and_the_table_says_how_they_ran(tables):
    _, n, one, _ = tables
    assert len({r["plant.bulk_modulus_pa"] for r in one}) == n
    for r in one:
        assert isinstance(r["clean"], bool) and isinstance(r["diverged"], bool)
        assert r["diverged"] or r["max_abs_e"] > 0
        assert 0.0 <= r["saturated_share"] <= 1.0
    stats = statistics(one, KEYS)
    assert [s["runs"] for s in stats] == [n, n]
    for s in stats:
        assert s["median_max_abs_e"] <= s["p95_max_abs_e"] <= s["worst_max_abs_e"]


def test_the_funnel_held_share_counts_plants_whose_funnel_held_throughout():
    def row(controller, share, diverged=False):
        return {"controller": controller, "label": controller, "max_abs_e": 1e-4, "diverged": diverged,
                "clean": not diverged, "funnel_share": share}
    rows = [row("C1", 0.0), row("C1", 0.0), row("C1", 1e-4), row("C1", 0.0, diverged=True),
            row("PID", None), row("PID", float("nan"))]
    c1, pid = statistics(rows, ["C1", "PID"])
    assert c1["funnel_held_share"] == pytest.approx(0.5)  # one brief exit and one divergence count against it
    assert pid["funnel_held_share"] is None  # no funnel to hold


# -- the command ---------------------------------------------------------------------------------------------------

def _fast_set() -> list[str]:
    return [arg for key, value in FAST.items() for arg in ("--set", f"{key}={value!r}")]


def test_montecarlo_command_writes_the_table_summary_and_figures(tmp_path, capsys):
    out = tmp_path / "mc"
    code = cli.main(["montecarlo", "2", "--samples", "6", "--seed", "3", "--controller", "C3", "--controller", "PID",
                     "--workers", "2", *_fast_set(), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert sorted(p.name for p in out.iterdir()) == ["max_error.png", "runs.parquet", "summary.md", "worst_C3.png",
                                                      "worst_PID.png"]
    assert "plant.position_noise.seed" not in __import__("ehservo.robustness.report", fromlist=["x"]).drawn_keys(
        read_parquet(out / "runs.parquet"))
    rows = read_parquet(out / "runs.parquet")
    assert len(rows) == 12
    assert rows == run_chunk(plant_set(seed=3), list(range(6)), KEYS)
    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert "| C3 (PPARC) | 6 |" in summary and "seed 3" in summary
    # the window max |e| covers travels with the rows and the summary, beside the whole run's
    assert "max |e| over the metrics window [2, 4) s of each run" in summary
    clean = [r for r in rows if not r["diverged"]]
    assert clean and all((r["window_start_s"], r["window_end_s"]) == (2.0, 4.0) for r in clean)
    assert all(r["run_max_abs_e"] >= r["max_abs_e"] for r in clean)
    # the table has both: its run column is the worst of the rows' run_max_abs_e
    pid = [r for r in clean if r["controller"] == "PID"]
    assert "run max \\|e\\|: median / worst (m)" in summary and f"/ {max(r['run_max_abs_e'] for r in pid):.3g} |" in summary
    assert "max |e| over the metrics window [2, 4) s of each run" in captured.out  # and the printed table's
    # stderr is no terminal here: progress as plain lines, the last one the end (ehservo.progress)
    assert captured.err.splitlines()[-1].startswith("montecarlo: 12/12 runs (100 %), in ") and "\r" not in captured.err


MC_BAD = [
    (["--samples", "0"], "--samples must lie in [1, 10,000,000], got 0"),
    (["--samples", "-3"], "--samples must lie in"),
    (["--samples", "4", "--vary", "friction,temperature"], "--vary temperature: no such quantity"),
    (["--samples", "4", "--vary", ","], "--vary: names no quantity"),
    (["--samples", "4", "--margin", "3"], "makes bulk_modulus non-physical"),
    (["--samples", "4", "--vary", "spool", "--margin", "1"], "makes spool non-physical"),
    (["--samples", "4", "--margin", "nan"], "--margin nan: must be a finite number >= 0"),
    (["--samples", "4", "--theta-margin", "-0.1"], "--theta-margin -0.1: must be a finite number >= 0"),
    (["--samples", "4", "--theta-margin", "3"], "--theta-margin 3 makes bulk_modulus non-physical"),
    (["--samples", "4", "--theta-margin", "nan"], "--theta-margin nan: must be a finite number >= 0"),
    (["--samples", "4", "--vary", "spool,noise", "--theta-margin", "0.3"],
     "--theta-margin 0.3: --vary draws no component of θ"),
    (["--samples", "4", "--controller", "C9"], "no controller 'C9'"),
    (["--samples", "4", "--workers", "0"], "--workers must be >= 1"),
    (["--samples", "4", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--samples", "4", "--threads", "0"], "--threads must lie in [1, 256]"),
    (["--samples", "100000000"], "--samples must lie in [1, 10,000,000]"),
    (["--samples", "4", "--scheduler", "tcp://127.0.0.1:9"], "cannot reach the Dask scheduler at tcp://127.0.0.1:9"),
    (["--samples", "4", "--set", "plant.mass_kg=-1.0"], "plant.mass_kg"),
]


@pytest.mark.parametrize("extra, message", MC_BAD, ids=[" ".join(a) for a, _ in MC_BAD])
def test_montecarlo_bad_input_is_refused_before_any_run(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    code = cli.main(["montecarlo", "2", *extra, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert not out.exists() or not any(out.iterdir())


def test_montecarlo_missing_scenario(tmp_path, capsys):
    assert cli.main(["montecarlo", str(tmp_path / "none.toml"), "--samples", "2", "--out", str(tmp_path / "o")]) == 2
    assert "scenario file not found" in capsys.readouterr().err
