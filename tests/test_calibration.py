"""The paper profile (ehservo.calibration) and named variants (ehservo.variants).

Under the shipped case files every published ablation row of Tables 3-4 is within
calibration.TOLERANCE (20 %) of the paper on max |e| and RMS e; the calibration is a
function of its seed alone, on any number of Dask workers; a variant changes exactly
the keys it names; bad input is refused with a message that names it.
"""

from __future__ import annotations

import io
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import ehservo
from ehservo import calibration, cli, paper
from ehservo.cluster import ClusterError, dask_client
from ehservo.scenarios import config_root
from ehservo.variants import VariantError, load_variant

FIRST_PROFILE = config_root() / "cases" / "variants" / "first_profile.toml"
REPO = Path(__file__).resolve().parents[1]  # the checkout: docs/calibration/ is not installed


def test_under_the_paper_profile_every_published_row_is_within_the_tolerance():
    rows = calibration.shipped_rows()
    assert [(r["case"], r["key"]) for r in rows] == [(p.case, p.key) for p in paper.PUBLISHED]
    for r in rows:
        for ratio in (r["max_ratio"], r["rms_ratio"]):
            assert abs(ratio - 1) <= calibration.TOLERANCE, r


def test_the_objective_is_the_sum_of_squared_log_ratios():
    exact = [{"max_abs_e": p.max_abs_e, "rms_e": p.rms_e, "diverged": False} for p in paper.PUBLISHED]
    assert calibration.objective(exact) == 0.0
    doubled = [dict(m, max_abs_e=2 * m["max_abs_e"]) for m in exact]
    halved = [dict(m, rms_e=m["rms_e"] / 2) for m in exact]
    assert calibration.objective(doubled) == pytest.approx(4 * math.log(2) ** 2)
    assert calibration.objective(halved) == pytest.approx(calibration.objective(doubled))  # symmetric in the ratio
    diverged = [dict(exact[0], diverged=True)] + exact[1:]
    assert calibration.objective(diverged) == pytest.approx(2 * math.log(1e6) ** 2)


def test_pprc_readings_of_theta_hat():
    assert calibration.pprc_theta(2, "nominal") == pytest.approx([1.5, 2e6, 1.4e-5, 0.2])  # Table 1's θ
    assert calibration.pprc_theta(2, "centre") == pytest.approx([1.5, 2.1e6, 1.4e-5, 0.2])  # Table 2's box
    assert calibration.pprc_theta(1, "initial") == [0.1, 1e6, 0.0, 0.05]  # C1's θ̂(0) as printed
    with pytest.raises(ValueError, match="unknown PPRC reading 'mean'"):
        calibration.pprc_theta(1, "mean")


def tiny(client):
    return calibration.calibrate(seed=3, generations=1, population=1, client=client).to_json()


def test_the_calibration_is_a_function_of_its_seed_alone_on_any_number_of_workers():
    in_process = tiny(None)
    with dask_client(workers=1) as client:
        one = tiny(client)
    with dask_client(workers=2) as client:
        two = tiny(client)
    assert in_process == one == two
    assert in_process["evaluations"] > 3 * 2 * len(calibration.FITTED)  # per reading: 2 DE generations, a polish


def test_another_seed_searches_elsewhere_and_each_phase_reports_its_progress():
    log = io.StringIO()  # no terminal: each phase's end line (ehservo.progress)
    a = calibration.calibrate(seed=3, generations=1, population=1, progress=log).values
    members = 1 * (len(calibration.FITTED) + 1)
    lines = [line for line in log.getvalue().splitlines() if ", in " in line]  # each phase's end, not the lines between
    assert [line.split(":")[1].strip() for line in lines] == [
        "global search", "polishing each reading of PPRC's θ̂", "sensitivity, held ranges, predictions"]
    assert lines[0].startswith(f"calibrate: global search: {2 * members}/{2 * members} evaluations (100 %)")
    assert lines[1].startswith(f"calibrate: polishing each reading of PPRC's θ̂: {len(calibration.PPRC_READINGS)}/")
    b = calibration.calibrate(seed=4, generations=1, population=1).values
    assert a != b


def test_an_unreachable_scheduler_and_no_workers_are_refused():
    with pytest.raises(ClusterError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        with dask_client(scheduler="tcp://127.0.0.1:9", timeout_s=2):
            pass
    with pytest.raises(ClusterError, match="workers must be >= 1, got 0"):
        with dask_client(workers=0):
            pass


@pytest.mark.parametrize("args, message", [
    (["--workers", "0"], "--workers must be >= 1, got 0"),
    (["--generations", "0"], "--generations must be >= 1, got 0"),
    (["--scheduler", "tcp://127.0.0.1:9"], "cannot reach the Dask scheduler at tcp://127.0.0.1:9"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:9"], "not allowed with argument"),
])
def test_calibrate_cli_bad_input_exits_2_before_any_run(tmp_path, capsys, args, message):
    assert cli.main(["calibrate", "--out", str(tmp_path / "out")] + args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "calibration.json").exists()


# -- variants ---------------------------------------------------------------------------------------


def flat(table, prefix=""):
    """{dotted key: value}, arrays as lists, so values compare with ==."""
    out = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = np.asarray(value).tolist() if isinstance(value, (list, np.ndarray)) else value
    return out


@pytest.mark.parametrize("case", [1, 2, 3])
def test_a_variant_changes_exactly_the_keys_it_names(case):
    variant = load_variant(FIRST_PROFILE)
    config = ehservo.load_case(case)
    named = variant.overrides_for(config.name)
    assert named, "the premise: the variant names keys of this case"
    plain = flat(tomllib.loads(ehservo.case_path(case).read_text()))
    applied = flat(ehservo.load_case(case, named).to_dict())
    loaded = flat(config.to_dict())
    changed = {k for k in loaded if loaded[k] != applied.get(k)}
    # what a named key of C1 reaches through `base = "C1"`: the same key of the controllers built on it
    inherited = {f"controllers.{k}.{key.split('.', 2)[2]}" for key in named if key.startswith("controllers.C1.")
                 for k, table in tomllib.loads(ehservo.case_path(case).read_text())["controllers"].items()
                 if table.get("base") == "C1" and f"controllers.{k}.{key.split('.', 2)[2]}" not in plain}
    assert changed <= set(named) | inherited
    assert {k for k in named if plain[k] != named[k]} <= changed  # and each named key did change (or already held)


def test_a_variant_naming_a_key_the_scenario_does_not_have_is_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[all]\n"controllers.C1.robust.sigma9" = 1.0\n')
    variant = load_variant(bad)
    with pytest.raises(ehservo.ConfigError, match="controllers.C1.robust.sigma9: override of a key the file does not"):
        ehservo.load_case(2, variant.overrides_for("case2"))


@pytest.mark.parametrize("text, message", [
    ('[all]\n"a.b" = 1\n', "name: missing or not a string"),
    ('name = "x"\n', "names no key"),
    ('name = "x"\n[all]\n', "[all] names no key"),
    ('name = "x"\nall = 3\n', "all: expected a table of keys"),
    ('name = "x"\n[all\n', "not valid TOML"),
])
def test_bad_variant_files_are_refused_with_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "variant.toml"
    path.write_text(text)
    with pytest.raises(VariantError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_variant(path)


@pytest.mark.parametrize("text, message", [
    ('name = "typo"\n[Case2]\n"controllers.C1.k1" = 1.0\n', "[Case2] is neither [all] nor a scenario name"),
    ('name = "other"\n[case3]\n"controllers.C1.k1" = 1.0\n', "names nothing for scenario 'case2'"),
])
def test_cli_a_variant_that_would_change_nothing_is_refused(tmp_path, capsys, text, message):
    # A misspelt scope must not pass as applied: the run would be headed "variant typo" and change nothing.
    path = tmp_path / "variant.toml"
    path.write_text(text)
    assert cli.main(["reproduce", "--case", "2", "--variant", str(path), "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_variant_that_does_not_exist_exits_2(tmp_path, capsys):
    code = cli.main(["reproduce", "--case", "2", "--variant", str(tmp_path / "none.toml"), "--out", str(tmp_path)])
    assert code == 2 and "variant file not found" in capsys.readouterr().err


# max |e| and RMS e as README printed them before the calibration (commit 3ccea62), every row
FIRST_TABLES = {
    1: {"C1": ("1.18e-04", "7.69e-05"), "C2": ("3.28e-04", "1.64e-04"), "C3": ("7.30e-04", "1.74e-04"),
        "PID": ("1.00e-03", "4.24e-04")},
    2: {"C1": ("4.83e-06", "2.29e-06"), "C2": ("3.46e-05", "3.29e-06"), "C3": ("3.08e-05", "2.26e-05"),
        "C4": ("2.11e-04", "4.45e-05"), "PID": ("9.97e-04", "4.37e-04")},
    3: {"C1": ("9.56e-06", "2.50e-06"), "PID": ("3.31e-04", "9.40e-05")},
}


@pytest.mark.parametrize("case", [1, 2, 3])
def test_the_first_profile_variant_gives_back_the_tables_ehservo_printed_before(case):
    variant = load_variant(FIRST_PROFILE)
    config = ehservo.load_case(case, variant.overrides_for(f"case{case}"))
    printed = {}
    for key in config.controller_keys:
        m = ehservo.simulate(config, key, trace=False).metrics
        printed[key] = (f"{m['max_abs_e']:.2e}", f"{m['rms_e']:.2e}")
    assert printed == FIRST_TABLES[case]


def significant(x, digits=3):
    return float(f"{x:.{digits - 1}e}")


@pytest.mark.parametrize("case", [1, 2, 3])
def test_every_case_file_carries_the_one_calibrated_set(case):
    # One set for every case: the shipped values are docs/calibration's, to three digits, in each file.
    cal = json.loads((REPO / "docs" / "calibration" / "calibration.json").read_text())
    d = ehservo.load_case(REPO / "firmware_config" / "cases" / f"case{case}.toml").to_dict()
    values = {c.name: c for c in calibration.OPEN_CHOICES}
    for name, value in cal["values"].items():
        choice = values[name]
        if case not in choice.cases:
            continue
        for key in choice.keys:
            shipped = d
            for part in key.split("."):
                shipped = shipped[part]
            assert shipped == significant(value), (key, shipped, value)
    if case in calibration.PPRC_KEY:
        theta = d["controllers"][calibration.PPRC_KEY[case]]["initial_theta"]
        assert list(theta) == pytest.approx(calibration.pprc_theta(case, cal["reading"]))
