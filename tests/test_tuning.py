"""ehservo tune: the objective, a small study end to end whose tuned file runs through simulate, a study
resumed from SQLite, and bad input refused before any trial."""

from __future__ import annotations

import csv
import json
import re
import tomllib

import pytest

import ehservo
from ehservo import cli
from ehservo.robustness import tuning
from ehservo.scenarios import config_root

FAST = ["--set", "simulation.duration_s=4.0", "--set", "metrics.window_s=2.0"]


def test_the_objective_penalises_bad_runs_and_counts_them():
    good = [{"diverged": False, "saturated_share": 0.0, "max_abs_e": 1e-4 * (i + 1)} for i in range(20)]
    assert tuning.Objective().of(good) == pytest.approx(1.9e-3)  # the 19th of 20: the 95th percentile
    diverged = good[:19] + [{"diverged": True, "saturated_share": 0.0, "max_abs_e": 1e-5}]
    saturated = good[:19] + [{"diverged": False, "saturated_share": 0.5, "max_abs_e": 1e-5}]
    for rows in (diverged, saturated):
        assert tuning.Objective().of(rows) == pytest.approx(1.9e-3 + tuning.PENALTY_M / 20)
    # Within the allowance a run counts as it is, clipped (PID) or not: only the share decides.
    brief = good[:19] + [{"diverged": False, "saturated_share": 0.005, "max_abs_e": 1e-5}]
    assert tuning.Objective().of(brief) == pytest.approx(1.8e-3)  # it replaced the largest, 2e-3
    many = [{"diverged": True, "saturated_share": 0.0, "max_abs_e": 1e-5}] * 10 + good[:10]
    assert tuning.Objective().of(many) == pytest.approx(tuning.PENALTY_M * 1.5)


def test_the_tail_objectives_see_the_worst_plants_and_the_funnel():
    rows = [{"diverged": False, "saturated_share": 0.0, "max_abs_e": 1e-4 * (i + 1), "funnel_share": 0.0}
            for i in range(20)]
    rows[-1] = {**rows[-1], "max_abs_e": 5e-3}  # one bad plant among twenty
    assert tuning.Objective().of(rows) == pytest.approx(1.9e-3)  # the 95th percentile does not see it
    assert tuning.Objective("worst").of(rows) == pytest.approx(5e-3)
    assert tuning.Objective("cvar", tail_share=0.1).of(rows) == pytest.approx((5e-3 + 1.9e-3) / 2)  # worst 2
    assert tuning.Objective("cvar", tail_share=0.12).of(rows) == pytest.approx((5e-3 + 1.9e-3 + 1.8e-3) / 3)
    assert tuning.Objective("cvar", tail_share=0.025).describe() == "CVaR of the worst 2.5 % of max |e|"  # not "2%"
    outside = [dict(r) for r in rows]
    outside[0]["funnel_share"] = 0.5  # the best plant, half its run outside the funnel
    assert tuning.Objective("worst", funnel_weight_m=9e-3).of(outside) == pytest.approx(5e-3)
    assert tuning.Objective("worst", funnel_weight_m=2e-2).of(outside) == pytest.approx(1e-4 + 1e-2)
    no_funnel = [{**r, "funnel_share": None} for r in rows]  # a PID: nothing to leave
    assert tuning.Objective("worst", funnel_weight_m=1.0).of(no_funnel) == pytest.approx(5e-3)
    for bad, message in ((dict(statistic="median"), "'median' is not one of p95, worst, cvar"),
                         (dict(tail_share=0.0), r"tail share must lie in \(0, 1\]"),
                         (dict(funnel_weight_m=-1.0), "funnel weight must be a finite number >= 0 m")):
        with pytest.raises(tuning.TuningError, match=message):
            tuning.Objective(**bad)


def test_the_search_space_follows_the_controller():
    config = ehservo.load_case(2)
    spec = config.to_dict()["controllers"]
    keys = lambda k: [g.key for g in tuning.search_space(spec[k], 1e-3)]  # noqa: E731
    assert "network.rate_w1" in keys("C1") and "rate_theta" in keys("C1")
    assert "network.rate_w1" not in keys("C3") and "rate_theta" in keys("C3")
    assert "rate_theta" not in keys("C4")  # PPRC does not adapt
    assert keys("PID") == ["kp_per_m", "ki_per_m_s", "kd_s_per_m", "kv_s_per_m"]
    eta = next(g for g in tuning.search_space(spec["C1"], 1e-3) if g.key == "eta2_s")
    assert (eta.low, eta.high) == (1e-3, 5e-2)
    with pytest.raises(tuning.TuningError, match="'arc_eso_nn' cannot be tuned"):
        tuning.search_space(spec["C2"], 1e-3)


def tune_c3(db, out, *, trials: int, workers: int, period: str = "1e-3") -> int:
    """ehservo tune of Case 2's PPARC on 4 short plants, stored in `db`."""
    return cli.main(["tune", "2", "--controller", "C3", "--period", period, "--delay", "1", "--trials", str(trials),
                     "--plants", "4", "--seed", "5", "--workers", str(workers), "--storage", f"sqlite:///{db}",
                     *FAST, "--out", str(out)])


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    db = out / "study.db"
    return tune_c3(db, out, trials=3, workers=2), out, db


def test_tune_writes_the_tuned_scenario_trials_and_plots(tuned):
    code, out, _ = tuned
    assert code == 0
    assert {"tuned.toml", "trials.csv", "history.png", "importance.png", "summary.md"} <= {p.name for p in out.iterdir()}
    with open(out / "trials.csv", encoding="utf-8") as f:
        trials = list(csv.DictReader(f))
    assert len(trials) == 3 and all(float(t["objective_m"]) > 0 for t in trials)
    doc = tomllib.loads((out / "tuned.toml").read_text(encoding="utf-8"))
    assert doc["simulation"]["controller_period_s"] == 1e-3 and doc["simulation"]["input_delay_periods"] == 1
    assert doc["simulation"]["plant_substeps"] == 10  # the plant keeps Case 2's 100 µs step
    best = min(trials, key=lambda t: float(t["objective_m"]))
    assert doc["controllers"]["C3"]["k1"] == pytest.approx(float(best["k1"]))
    assert doc["controllers"]["C3"]["robust"]["sigma1_m2_s3"] == pytest.approx(float(best["robust.sigma1_m2_s3"]))
    assert "Objective (the 95th percentile of max |e| over the plants" in (out / "summary.md").read_text(encoding="utf-8")


def test_the_tuned_file_round_trips_through_simulate(tuned, tmp_path, capsys):
    _, out, _ = tuned
    config = ehservo.load_case(str(out / "tuned.toml"))
    assert config.controller_keys == ehservo.load_case(2).controller_keys
    assert cli.main(["simulate", str(out / "tuned.toml"), "--controller", "C3", "--no-trace",
                     "--out", str(tmp_path / "sim")]) == 0
    capsys.readouterr()
    record = json.loads((tmp_path / "sim" / "case2.json").read_text(encoding="utf-8"))["controllers"]["C3"]
    assert record == {"label": "PPARC", **{k: record[k] for k in record if k != "label"}}
    assert record["max_abs_e"] == ehservo.simulate(config, "C3", trace=False).metrics["max_abs_e"]


def test_a_study_starts_from_the_files_own_gains_and_is_the_same_for_a_seed(tmp_path, capsys):
    """Trial 0 is the file's gains (its objective the printed start value); two studies of one seed agree."""
    tuned_pid = config_root() / "cases" / "tuned" / "case2_PID_1khz_delay1.toml"
    trials = []
    for run in ("a", "b"):
        assert cli.main(["tune", str(tuned_pid), "--controller", "PID", "--period", "1e-3", "--delay", "1",
                         "--trials", "3", "--plants", "3", "--seed", "3", "--workers", "1", "--objective", "cvar",
                         *FAST, "--out", str(tmp_path / run)]) == 0
        start = float(re.search(r"objective (\S+) with the file's gains", capsys.readouterr().out).group(1))
        with open(tmp_path / run / "trials.csv", encoding="utf-8") as f:
            trials.append(list(csv.DictReader(f)))
    assert trials[0] == trials[1]
    own = ehservo.load_case(str(tuned_pid)).to_dict()["controllers"]["PID"]
    first = trials[0][0]
    assert {k: float(first[k]) for k in ("kp_per_m", "ki_per_m_s", "kd_s_per_m", "kv_s_per_m")} == {
        k: pytest.approx(own[k], rel=1e-12) for k in ("kp_per_m", "ki_per_m_s", "kd_s_per_m", "kv_s_per_m")}
    assert float(first["objective_m"]) == pytest.approx(start, rel=1e-3)  # printed to 4 digits
    assert "CVaR of the worst 10 % of max |e|" in (tmp_path / "a" / "summary.md").read_text(encoding="utf-8")


def test_validation_adopts_only_gains_better_where_tuned_and_where_not():
    v = lambda own, tuned, improved: tuning.Validation(8, 4, own, tuned, improved)  # noqa: E731
    assert v(2e-4, 1e-4, True).adopted
    assert not v(1e-4, 2e-4, True).adopted  # better on the tuning plants, worse on the others: overfitted
    assert not v(1e-4, 1e-4, True).adopted  # no better: the file stands
    assert not v(2e-4, 1e-4, False).adopted  # no trial beat the file's gains where they were tuned
    assert v(1e-4, 2e-4, True).describe() == ("validated on 8 plants of seed 4: the file's gains 0.0001, the tuned "
                                              "0.0002: not adopted: the file's own gains kept")
    result = tuning.TuningResult("PID", {"controllers.PID.kp_per_m": 300.0}, 1e-4, 2e-4, tuning.Objective(), [], None)
    assert tuning.gains_to_write(result, None) == result.overrides  # no validation: the tuned
    assert tuning.gains_to_write(result, v(2e-4, 1e-4, True)) == result.overrides
    assert tuning.gains_to_write(result, v(1e-4, 2e-4, True)) == {}  # not adopted: the file's own


def test_tune_validates_on_plants_of_another_seed_and_writes_what_it_adopts(tmp_path, capsys):
    tuned_pid = config_root() / "cases" / "tuned" / "case2_PID_1khz_delay1.toml"
    own = ehservo.load_case(str(tuned_pid)).to_dict()["controllers"]["PID"]
    gains = ("kp_per_m", "ki_per_m_s", "kd_s_per_m", "kv_s_per_m")
    # one trial: the file's own gains, the same on any plants, never adopted; four from a poor kp: adopted.
    # The validation seed as given, or by default --seed + 2 (not + 1: the robustness table's for --seed 1)
    for trials, start, seed in (("1", [], None), ("4", ["--set", "controllers.PID.kp_per_m=20"], "8")):
        out = tmp_path / trials
        assert cli.main(["tune", str(tuned_pid), "--controller", "PID", "--period", "1e-3", "--delay", "1",
                         "--trials", trials, "--plants", "3", "--seed", "3", "--workers", "1", "--validate", "3",
                         *(["--validation-seed", seed] if seed else []), *FAST, *start, "--out", str(out)]) == 0
        said = capsys.readouterr().out
        seed = seed or "5"
        found = re.search(rf"validated on 3 plants of seed {seed}: the file's gains (\S+), the tuned (\S+): (adopted|"
                          r"not adopted: the file's own gains kept)\n", said)
        assert found, said
        own_value, tuned_value, verdict = float(found.group(1)), float(found.group(2)), found.group(3)
        summary = (out / "summary.md").read_text(encoding="utf-8")
        assert f"validation plants of seed {seed}" in summary and found.group(1) in summary
        written = tomllib.loads((out / "tuned.toml").read_text(encoding="utf-8"))["controllers"]["PID"]
        with open(out / "trials.csv", encoding="utf-8") as f:
            best = min(csv.DictReader(f), key=lambda t: float(t["objective_m"]))
        if trials == "1":
            assert own_value == tuned_value and verdict != "adopted"
            assert {k: written[k] for k in gains} == {k: own[k] for k in gains}
        else:
            assert verdict == "adopted" and tuned_value < own_value
            assert {k: written[k] for k in gains} == {k: pytest.approx(float(best[k])) for k in gains}
            assert best["kp_per_m"] != "20.0"


def test_own_params_outside_the_ranges_are_not_enqueued():
    spec = ehservo.load_case(2).to_dict()["controllers"]["PID"]
    space = tuning.search_space(spec, 1e-3)
    assert tuning.own_params(spec, space, []) == {k: spec[k] for k in ("kp_per_m", "ki_per_m_s", "kd_s_per_m",
                                                                       "kv_s_per_m")}
    assert tuning.own_params({**spec, "kp_per_m": 5000.0}, space, []) is None
    c1 = ehservo.load_case(str(config_root() / "cases" / "tuned" / "case2_C1_1khz_delay1.toml")).to_dict()[
        "controllers"]["C1"]
    c1_space = tuning.search_space(c1, 1e-3)
    assert tuning.own_params(c1, c1_space, ["linear", "barrier"])["error_transformation"] == c1["error_transformation"]


def test_a_study_resumes_from_its_storage(tuned, tmp_path, capsys):
    _, _, db = tuned
    out = tmp_path / "more"
    assert tune_c3(db, out, trials=4, workers=1) == 0
    printed = capsys.readouterr().out
    # three were stored: one more to reach four (stdout is no terminal here: ehservo.progress's end line)
    assert re.search(r"(?m)^tuning C3: 1/1 trials \(100 %\), in \d+ s", printed), printed
    with open(out / "trials.csv", encoding="utf-8") as f:
        assert len(list(csv.DictReader(f))) == 4


def test_a_study_stored_for_another_setup_is_refused(tuned, tmp_path, capsys):
    _, _, db = tuned
    out = tmp_path / "other"
    assert tune_c3(db, out, trials=4, workers=1, period="2e-3") == 2
    assert "was tuned on another setup" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


TUNE_BAD = [
    (["--trials", "0"], "--trials must be >= 1, got 0"),
    (["--plants", "0"], "--plants must be >= 1"),
    (["--period", "0"], "--period must be > 0 s"),
    (["--delay", "-1"], "--delay must be >= 0"),
    (["--delay", "99"], "simulation.input_delay_periods"),
    (["--max-saturated", "2"], "--max-saturated must lie in [0, 1]"),
    (["--storage", "postgres://x"], "expected sqlite:///FILE.db"),
    (["--storage", "sqlite:///no/such/folder/x.db"], "folder no/such/folder does not exist"),
    (["--seed", "-2"], "--seed must be >= 0"),
    (["--controller", "C2"], "--controller C2: controller type 'arc_eso_nn' cannot be tuned"),
    (["--controller", "C9"], "no controller 'C9'"),
    (["--vary", "colour"], "--vary colour: no such quantity"),
    (["--scheduler", "tcp://127.0.0.1:9"], "cannot reach the Dask scheduler"),
    (["--objective", "median"], "invalid choice: 'median'"),
    (["--objective", "cvar", "--tail-share", "0"], "--tail-share: the tail share must lie in (0, 1], got 0.0"),
    (["--funnel-weight", "-1"], "--funnel-weight: the funnel weight must be a finite number >= 0 m"),
    (["--controller", "PID", "--transformation", "barrier"], "controller PID (pid) has no error transformation"),
    (["--validate", "-1"], "--validate must be >= 0 plants, got -1"),
    (["--validate", "4", "--seed", "6", "--validation-seed", "6"], "--validation-seed 6: the tuning's own --seed"),
    (["--validate", "4", "--validation-seed", "-3"], "--validation-seed must be >= 0, got -3"),
    (["--validation-seed", "5"], "--validation-seed 5: validates nothing without --validate N"),
    (["--validate", "0", "--validation-seed", "5"], "--validation-seed 5: validates nothing without --validate N"),
    (["--validate", "10000001"], "--validate must be at most 10,000,000 plants, got 10000001"),
    (["--plants", "10000001"], "--plants must be at most 10,000,000 plants, got 10000001"),
]


@pytest.mark.parametrize("extra, message", TUNE_BAD, ids=[" ".join(a) for a, _ in TUNE_BAD])
def test_tune_bad_input_is_refused_before_any_trial(tmp_path, capsys, extra, message):
    argv = {"--controller": "C1", "--period": "1e-3", "--trials": "2"}
    flags = [a for a in extra if a.startswith("--")]
    base = [x for k, v in argv.items() if k not in flags for x in (k, v)]
    out = tmp_path / "out"
    assert cli.main(["tune", "2", *base, *extra, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(_flat(v, key + ".") if isinstance(v, dict) else {key: v.tolist() if hasattr(v, "tolist") else v})
    return out


@pytest.mark.parametrize("key", ["C1", "C3", "PID"])
def test_the_shipped_tuned_files_are_case2_in_the_canopen_loop_with_only_the_gains_changed(key):
    from ehservo import study
    from ehservo.scenarios import loop_overrides

    path = study.tuned_scenario(2, key)
    tuned = _flat(ehservo.load_case(str(path)).to_dict())
    base = ehservo.load_case(2, study.ROBUSTNESS_OVERRIDES)
    expected = _flat(ehservo.load_case(2, {**study.ROBUSTNESS_OVERRIDES,
                                           **loop_overrides(base, *study.CANOPEN_LOOP)}).to_dict())
    changed = {k for k in tuned if tuned[k] != expected[k]}
    spec = base.to_dict()["controllers"][key]
    space = {f"controllers.{key}.{g.key}" for g in tuning.search_space(spec, 1e-3)}
    if spec["type"] == "ppnarc":  # the tail retune searched the error transformation too
        space.add(f"controllers.{key}.error_transformation")
    assert changed and changed <= space
    assert tuned.keys() == expected.keys()


def test_the_summary_shows_a_searched_error_transformation_by_name():
    result = tuning.TuningResult(controller="C1", overrides={"controllers.C1.k1": 12.5,
                                                             "controllers.C1.rate_theta": [1.0, 2.0],
                                                             "controllers.C1.error_transformation": "barrier"},
                                 best_value=1e-4, start_value=2e-4, objective=tuning.Objective("cvar"), trials=[],
                                 study=None)
    text = tuning.summary_markdown("t", [], result)
    assert "| `controllers.C1.error_transformation` | barrier |" in text and "| `controllers.C1.k1` | 12.5 |" in text
