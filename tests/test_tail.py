"""ehservo.robustness.tail: what a controller's worst plants share, and each of them run again with one change."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

import ehservo
from ehservo import _core, cli, theta
from ehservo.robustness import plants as mc
from ehservo.robustness import tail
from ehservo.robustness.report import read_parquet
from ehservo.robustness.runner import run_chunk
from ehservo.scenarios import toml_document

FAST = {"simulation.duration_s": 4.0, "metrics.window_s": 2.0, "simulation.controller_period_s": 1e-3,
        "simulation.plant_substeps": 10}


def test_spearman_is_scipys_with_ties_and_nan_when_constant():
    rng = np.random.default_rng(3)
    x = rng.integers(0, 5, 40).astype(float)  # many ties
    y = x ** 2 + rng.normal(0, 3, 40)
    assert tail.spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, rel=1e-12)
    assert math.isnan(tail.spearman(np.ones(5), np.arange(5.0)))


def rows(n: int = 200) -> list[dict]:
    rng = np.random.default_rng(5)
    out = []
    for i in range(n):
        a, b = rng.uniform(1, 2), rng.uniform(1, 2)
        out.append({"sample": i, "controller": "C1", "plant.bulk_modulus_pa": a, "plant.mass_kg": b,
                    "max_abs_e": 1e-4 / a, "diverged": i == 7})
    return out


def test_the_worst_plants_are_the_largest_errors_a_diverged_one_first():
    r = rows()
    e = [x["max_abs_e"] for x in r]
    assert tail.worst_samples(r, 3) == [7, *sorted((i for i in range(len(r)) if i != 7), key=lambda i: -e[i])[:2]]


def test_association_finds_the_value_the_error_follows_and_where_the_worst_sit():
    assoc = tail.association(rows())
    assert [a.key for a in assoc] == ["plant.bulk_modulus_pa", "plant.mass_kg"]  # strongest first
    bulk, mass = assoc
    assert bulk.spearman < -0.95  # the error falls as βe grows (the diverged sample aside)
    assert abs(mass.spearman) < 0.2
    assert bulk.worst_percentile < 10  # the worst 5 % are the softest oil
    assert 20 < mass.worst_percentile < 80


def test_extreme_draws_name_the_corner_a_plant_sits_in():
    r = rows()
    low = min(r, key=lambda x: x["plant.bulk_modulus_pa"])["sample"]
    middle = sorted(r, key=lambda x: x["plant.bulk_modulus_pa"])[100]["sample"]
    corners = tail.extreme_draws(r, [low, middle])
    assert corners[low].startswith("bulk_modulus_pa 0 %")
    assert "bulk_modulus_pa" not in corners[middle]


def test_each_ablation_is_one_change_on_the_drawn_plant():
    plants = mc.PlantSet.of_scenario(ehservo.case_path(2), FAST, vary=mc.DEFAULT_VARY, margin=0.1, seed=4)
    base = plants.base().to_dict()
    changes = tail.ablations(base, "C1", tail.sample_plant(plants, 3))
    assert set(changes) == {"no delay", "ideal valve", "nominal βe", "no noise", "no disturbance", "θ in the box",
                            "no networks", "barrier transformation"}  # Case 2's C1 is linear: the other is barrier
    assert "no networks" not in tail.ablations(base, "PID", tail.sample_plant(plants, 3))
    drawn, as_drawn = plants.sample(3)
    _, ideal = plants.sample(3, extra=changes["ideal valve"])
    a, b = as_drawn.to_dict(), ideal.to_dict()
    assert a["plant"]["valve"]["spool_dynamics"] and not b["plant"]["valve"]["spool_dynamics"]
    assert a["plant"]["bulk_modulus_pa"] == b["plant"]["bulk_modulus_pa"] == drawn["plant.bulk_modulus_pa"]
    b["plant"]["valve"]["spool_dynamics"] = True
    assert toml_document(a) == toml_document(b)  # that one change and nothing else


def test_theta_in_the_box_moves_only_what_is_outside_and_keeps_the_rest_of_theta():
    base = ehservo.load_case(2).to_dict()
    lo, hi = (np.array(base["parameter_box"][k]) for k in ("theta_min", "theta_max"))
    inside = dict(base["plant"])
    assert tail.theta_in_box(base, inside) == {} and tail.outside_box(base, inside) == ""
    # a soft oil with a low-gain valve: θ2 and θ4 below the box, θ1 and θ3 inside
    th = np.array([lo[0] + 0.5 * (hi[0] - lo[0]), lo[1] - 0.4 * (hi[1] - lo[1]), lo[2] + 0.25 * (hi[2] - lo[2]),
                   lo[3] - 0.2 * (hi[3] - lo[3])])
    plant = {**inside, **theta.physical(th, inside["mass_kg"])}
    assert tail.outside_box(base, plant) == (f"θ2 {th[1]:.3g}: 40 % of the box's width below, "
                                             f"θ4 {th[3]:.3g}: 20 % of the box's width below")
    moved = {**plant, **{k.removeprefix("plant."): v for k, v in tail.theta_in_box(base, plant).items()}}
    assert theta.of_plant(moved) == pytest.approx([th[0], lo[1], th[2], lo[3]], rel=1e-12)
    # clipped onto the box is on it, whatever the round trip θ → b, βe, Ci, kq → θ leaves in the last bits
    rng = np.random.default_rng(1)
    for _ in range(200):
        plant = {**inside, **theta.physical(lo + rng.uniform(-0.5, 1.5, 4) * (hi - lo), inside["mass_kg"])}
        moved = {**plant, **{k.removeprefix("plant."): v for k, v in tail.theta_in_box(base, plant).items()}}
        assert tail.outside_box(base, moved) == "" and tail.theta_in_box(base, moved) == {}
    high = {**inside, **theta.physical([hi[0] + 0.5 * (hi[0] - lo[0]), *th[1:]], inside["mass_kg"])}
    assert tail.outside_box(base, high).startswith(f"θ1 {hi[0] + 0.5 * (hi[0] - lo[0]):.3g}: 50 % of the box's "
                                                   "width above")


def test_the_nominal_bulk_modulus_keeps_theta3_and_theta4():
    base = ehservo.load_case(2).to_dict()
    soft = {**base["plant"], "bulk_modulus_pa": 0.8 * base["plant"]["bulk_modulus_pa"]}
    changed = {**soft, **{k.removeprefix("plant."): v for k, v in tail.nominal_bulk_modulus(base, soft).items()}}
    assert changed["bulk_modulus_pa"] == base["plant"]["bulk_modulus_pa"]
    assert theta.of_plant(changed)[2:] == pytest.approx(theta.of_plant(soft)[2:], rel=1e-12)  # θ3, θ4 kept
    assert theta.of_plant(changed)[1] == pytest.approx(theta.of_plant(base["plant"])[1], rel=1e-12)  # θ2 nominal


def test_theta_of_a_plant_table_is_the_plants_own_and_its_inverse():
    config = ehservo.load_case(2)
    plant = config.to_dict()["plant"]
    assert theta.of_plant(plant) == pytest.approx(np.array(_core.AsymmetricCylinder(config).theta), rel=1e-12)
    back = theta.physical(theta.of_plant(plant), plant["mass_kg"])
    assert back == pytest.approx({k: plant[k] for k in theta.PHYSICAL_KEYS}, rel=1e-12)


def test_ablate_reruns_each_sample_as_drawn_exactly_and_with_every_change():
    plants = mc.PlantSet.of_scenario(ehservo.case_path(2), FAST, vary=mc.DEFAULT_VARY, margin=0.1, seed=4)
    out = tail.ablate(plants, "C3", [2, 5])
    changes = ["as drawn", *tail.ablations(plants.base().to_dict(), "C3", tail.sample_plant(plants, 2))]
    assert [(r.sample, r.change) for r in out] == [(i, c) for i in (2, 5) for c in changes]
    reference = {r["sample"]: r for r in run_chunk(plants, [2, 5], ["C3"])}
    for r in out:
        if r.change == "as drawn":
            assert r.max_abs_e == reference[r.sample]["max_abs_e"]
            assert r.funnel_held == (reference[r.sample]["funnel_share"] == 0.0)
    assert len({r.max_abs_e for r in out if r.sample == 2}) > 3  # the changes change the run


def test_montecarlo_explains_the_tail_in_its_summary(tmp_path, capsys):
    out = tmp_path / "mc"
    sets = [arg for key, value in FAST.items() for arg in ("--set", f"{key}={value!r}")]
    code = cli.main(["montecarlo", "2", "--samples", "8", "--seed", "3", "--controller", "C3", "--workers", "1",
                     "--explain-tail", "2", *sets, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "explaining C3's tail: its 2 worst plants" in captured.out
    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert "## Why C3's tail fails (PPARC)" in summary and "![tail_C3.png](tail_C3.png)" in summary
    assert "| θ outside the box |" in summary and "| `theta.theta4` |" in summary  # θ beside the draws
    table = [line for line in summary.splitlines() if line.startswith("| ") and "as drawn" not in line]
    worst = tail.worst_samples(read_parquet(out / "runs.parquet"), 2)
    assert [line.split(" | ")[0] for line in table[-2:]] == [f"| {i}" for i in worst]
    assert (out / "tail_C3.png").read_bytes()[:4] == b"\x89PNG"


def test_a_tail_larger_than_the_set_is_refused(tmp_path, capsys):
    assert cli.main(["montecarlo", "2", "--samples", "4", "--explain-tail", "5", "--out", str(tmp_path / "o")]) == 2
    assert "--explain-tail must lie in [0, 4]" in capsys.readouterr().err
