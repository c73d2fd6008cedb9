"""The pytest plugin (ehservo.testing.plugin), as a user's suite sees it, run by pytester: outcomes with their
margin and interval in the failure, artifacts for failing tests only, JUnit properties, baselines within and
beyond their tolerances, Monte Carlo plants as parameters, and the vcan skip and --ehservo-require-vcan."""

from __future__ import annotations

import base64
import json
import threading
import time
import xml.etree.ElementTree as ET

import numpy as np
import pyarrow.parquet as pq

import ehservo
from ehservo.robustness.plants import DEFAULT_VARY, PlantSet
from ehservo.scenarios import config_root

SUITE = """
from ehservo.testing import assert_always, assert_in_funnel, assert_response

def test_tracks(ehservo_run):
    run = ehservo_run(1, controller="C1")
    assert_always(run, "abs_e", "<", 0.01, during=(1.0, 10.0))
    assert_in_funnel(run)

def test_too_tight(ehservo_run):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 2.0, "metrics.window_s": 2.0})
    assert_always(run, "abs_e", "<", 1e-9, during=(0.5, 2.0))

def test_never_triggered(ehservo_run):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    assert_response(run, ("abs_e", ">", 1.0), ("u", "==", 0.0), within=0.01)

def test_a_fault_on_the_rig(ehservo_rig):
    run = ehservo_rig(duration_s=0.6, faults=["freeze:position_sensor@0.4"])
    assert_response(run, ("faults", ">", 0), ("rpdo_safe", "==", 1), within=run.metrics["period_s"])
    assert_always(run, "faults", "==", 0)
"""


def test_outcomes_margins_intervals_and_artifacts_of_failing_tests_only(pytester, tmp_path):
    pytester.makepyfile(test_user=SUITE)
    artifacts, junit = tmp_path / "artifacts", tmp_path / "junit.xml"
    result = pytester.runpytest(f"--ehservo-artifacts={artifacts}", f"--junitxml={junit}")
    result.assert_outcomes(passed=1, failed=3)
    out = result.stdout.str()
    result.stdout.fnmatch_lines([
        "*CheckFailed: FAIL: always abs_e < 1e-09 during [[]0.5, 2[]] s; first failing interval [[]0.5, *[]] s; "
        "margin -*",
        "*CheckFailed: UNTESTED: abs_e > 1 → u == 0 within 0.01 s*the trigger abs_e > 1 never fired*",
        "*CheckFailed: FAIL: always faults == 0 during [[]0, 0.599[]] s; first failing interval [[]0.4*, 0.599[]] s*",
    ])
    assert "ehservo artifacts" in out and str(artifacts) in out
    summary = out.split("ehservo artifacts of the failing tests", 1)[1]  # also where --tb=no would leave them
    assert summary.count(str(artifacts)) == 3 and "test_too_tight" in summary
    folders = sorted(p.name for p in artifacts.iterdir())
    assert folders == ["test_user.py_test_a_fault_on_the_rig", "test_user.py_test_never_triggered",
                       "test_user.py_test_too_tight"]  # nothing for the test that passed

    tight = artifacts / "test_user.py_test_too_tight"
    assert (tight / "check0_abs_e.png").stat().st_size > 10_000
    trace = pq.read_table(tight / "run0_case1_C1" / "trace.parquet").to_pydict()
    assert trace["t"][0] == 0.0 and len(trace["abs_e"]) == 20000  # every sample of the 2 s at 10 kHz
    as_run = ehservo.load_case(tight / "run0_case1_C1" / "scenario.toml")  # the scenario as run loads again
    assert as_run.duration_s == 2.0
    assert "FAIL" in (tight / "verdicts.md").read_text()

    rig = artifacts / "test_user.py_test_a_fault_on_the_rig"
    run_dir = next(p for p in rig.iterdir() if p.is_dir())
    assert (run_dir / "bus.asc").stat().st_size > 1000
    assert "position_sensor" in (run_dir / "rig.toml").read_text()
    assert ehservo.load_case(run_dir / "scenario.toml").name == ehservo._core.load_rig(str(
        config_root() / "rig" / "rig.toml")).scenario.name  # the rig's scenario as run loads again
    assert sorted(p.name for p in rig.glob("*.png")) == ["check1_faults.png"]  # the response passed

    props = {p.get("name"): p.get("value") for p in ET.parse(junit).getroot().iter("property")}
    assert float(props["case1 C1: max_abs_e"]) > 0 and "rig rig.toml: max_abs_e_running" in props


def test_the_html_report_links_the_artifacts_and_embeds_the_figures(pytester, tmp_path):
    pytester.makepyfile(test_user="""
from ehservo.testing import assert_always

def test_too_tight(ehservo_run):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    assert_always(run, "abs_e", "<", 1e-9, during=(0.5, 1.0))

def test_loose(ehservo_run):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    assert_always(run, "abs_e", "<", 1.0)
""")
    artifacts, html = tmp_path / "artifacts", tmp_path / "report.html"
    result = pytester.runpytest(f"--ehservo-artifacts={artifacts}", f"--html={html}", "--self-contained-html")
    result.assert_outcomes(passed=1, failed=1)
    page = html.read_text(encoding="utf-8")
    folder = artifacts / "test_user.py_test_too_tight"
    assert folder.as_uri() in page and "ehservo artifacts" in page  # the link to the failure's folder
    embedded = (folder / "check0_abs_e.png").read_bytes()
    assert base64.b64encode(embedded).decode("ascii") in page  # the figure itself, not a path to it
    assert "test_loose" in page and not (artifacts / "test_user.py_test_loose").exists()


def test_the_default_artifacts_go_under_pytests_basetemp_and_a_plain_assert_leaves_the_runs(pytester):
    pytester.makepyfile(test_user="""
def test_plain(ehservo_run):
    run = ehservo_run(1, overrides={"simulation.duration_s": 0.5, "metrics.window_s": 0.5})
    assert run.metrics["max_abs_e"] < 0
""")
    base = pytester.path / "base"
    result = pytester.runpytest(f"--basetemp={base}")
    result.assert_outcomes(failed=1)
    folder = base / "ehservo-artifacts" / "test_user.py_test_plain"
    assert str(folder) in result.stdout.str()
    assert (folder / "run0_case1_C1.png").is_file()  # no assessment: the run's |e| and ρ
    assert "none: the test failed outside the assessments" in (folder / "verdicts.md").read_text()


BASELINE_SUITE = """
def test_metrics(ehservo_run, ehservo_baseline):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    ehservo_baseline.check_metrics(run, ["max_abs_e", "rms_e", "diverged"])

def test_trace(ehservo_run, ehservo_baseline):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 0.5, "metrics.window_s": 0.5})
    ehservo_baseline.check_trace(run, ["e", "u"], every=10, rtol=1e-6, atol=1e-12)
"""


def test_baselines_missing_written_within_and_beyond_their_tolerance(pytester):
    pytester.makepyfile(test_base=BASELINE_SUITE)
    result = pytester.runpytest()
    result.assert_outcomes(failed=2)
    result.stdout.fnmatch_lines(["*no baseline *test_metrics.case1_C1.metrics.json: run pytest with --ehservo-rebaseline*"])
    pytester.runpytest("--ehservo-rebaseline").assert_outcomes(passed=2)
    pytester.runpytest().assert_outcomes(passed=2)

    stored = pytester.path / "baselines" / "test_base" / "test_metrics.case1_C1.metrics.json"
    values = json.loads(stored.read_text())
    values["max_abs_e"] *= 1 + 1e-8  # inside rtol 1e-6: another platform's last bits
    stored.write_text(json.dumps(values))
    pytester.runpytest().assert_outcomes(passed=2)
    values["max_abs_e"] *= 1 + 1e-4
    values["rms_e"] *= 1 - 1e-4
    stored.write_text(json.dumps(values))
    result = pytester.runpytest("-k", "metrics")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*2 metric(s) off the baseline*", "*max_abs_e: *, baseline *: off by *(0.0001 relative)*",
                                 "*rms_e: *"])

    trace = pytester.path / "baselines" / "test_base" / "test_trace.case1_C1.trace.parquet"
    table = pq.read_table(trace).to_pydict()
    import pyarrow as pa
    table["u"] = [u * (1 + 1e-8) for u in table["u"]]  # every sample, inside rtol 1e-6
    pq.write_table(pa.table(table), trace)
    pytester.runpytest("-k", "trace").assert_outcomes(passed=1)
    table["u"][37] += 1e-3
    pq.write_table(pa.table(table), trace)
    result = pytester.runpytest("-k", "trace")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*u: 1 of 500 samples off, the first at t = 0.037 s*"])


def test_monte_carlo_plants_as_parameters_by_seed_and_index(pytester):
    # The tuned PPNARC on the robustness study's box (the paper's gains diverge on plants of that box).
    tuned = config_root() / "cases" / "tuned" / "case2_C1_1khz_delay1.toml"
    pytester.makepyfile(test_plants=f"""
import json, pytest

@pytest.mark.ehservo_plants({str(tuned)!r}, count=3, seed=7)
def test_plant(ehservo_plant, ehservo_run):
    run = ehservo_run({str(tuned)!r}, overrides={{**ehservo_plant.overrides, "simulation.duration_s": 0.5,
                                                  "metrics.window_s": 0.5}})
    print("PLANT", json.dumps({{"id": str(ehservo_plant), "overrides": ehservo_plant.overrides}}))
    assert not run.metrics["diverged"]

def test_without_the_marker(ehservo_plant):
    pass
""")
    result = pytester.runpytest("-s", "-v")
    result.assert_outcomes(passed=3, errors=1)
    result.stdout.fnmatch_lines(["*test_plant?seed7-plant0? PLANT*", "PASSED", "*test_plant?seed7-plant1? PLANT*",
                                 "PASSED", "*test_plant?seed7-plant2? PLANT*", "PASSED",
                                 "*needs @pytest.mark.ehservo_plants*"])
    drawn = [json.loads(line.split("PLANT ", 1)[1]) for line in result.stdout.lines if line.startswith("PLANT ")]
    plants = PlantSet.of_scenario(tuned, {}, vary=DEFAULT_VARY, margin=0.1, seed=7)
    for i, plant in enumerate(sorted(drawn, key=lambda d: d["id"])):
        assert plant["id"] == f"seed7-plant{i}"
        expected = plants.draws(i)
        assert plant["overrides"].keys() == expected.keys()
        assert np.allclose([plant["overrides"][k] for k in expected], list(expected.values()))


VCAN_SUITE = """
import pytest

@pytest.mark.ehservo_vcan
def test_over_the_bus(ehservo_vcan):
    ehservo_vcan(duration_s=1.0)
"""


def test_the_vcan_fixture_skips_with_its_reason_and_the_option_makes_that_a_failure(pytester):
    # Where the VM cannot run (here: no kernel prepared in the cache, the real not_ready() asked) the test is
    # skipped saying why; --ehservo-require-vcan turns that into a failure. Whatever would install, fetch or
    # boot fails the inner session. Patched for it only (pytester runs it in this process): undone when it ends.
    empty_cache = pytester.path / "empty-cache"
    empty_cache.mkdir()
    pytester.makeconftest(f"""
import pytest
from pathlib import Path
from ehservo import vcan_vm

def _must_not_run(*args, **kwargs):
    raise AssertionError("a test session must not install, fetch or boot anything to find out")

@pytest.fixture(scope="session", autouse=True)
def _no_vm_here():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(vcan_vm, "default_cache_dir", lambda: Path({str(empty_cache)!r}))
        mp.setattr(vcan_vm, "host_has_vcan", lambda *a, **k: False)
        for name in ("prepare", "ensure_host_tools", "run_with_vcan"):
            mp.setattr(vcan_vm, name, _must_not_run)
        yield
""")
    pytester.makepyfile(test_vcan=VCAN_SUITE)
    result = pytester.runpytest("-rs")
    result.assert_outcomes(skipped=1)
    result.stdout.fnmatch_lines(["*SKIPPED*the vcan VM cannot run here: the vcan VM is not prepared (missing: *a "
                                 "prepared kernel)*--prepare*"])
    result = pytester.runpytest("--ehservo-require-vcan")
    result.assert_outcomes(errors=1)  # the fixture's setup fails: the run as a whole fails
    result.stdout.fnmatch_lines(["*--ehservo-require-vcan: the vcan VM cannot run here: the vcan VM is not prepared*"])
    result = pytester.runpytest("-m", "not ehservo_vcan")
    result.assert_outcomes(deselected=1)
    # Using the fixture marks the test, written or not.
    pytester.makepyfile(test_vcan="""
def test_unmarked(ehservo_vcan):
    ehservo_vcan(duration_s=1.0)
""")
    pytester.runpytest("-m", "not ehservo_vcan").assert_outcomes(deselected=1)
    from ehservo import vcan_vm
    assert vcan_vm.prepare.__name__ == "prepare" and vcan_vm.default_cache_dir.__name__ == "default_cache_dir"


def test_two_runs_of_one_test_keep_a_baseline_each(pytester):
    pytester.makepyfile(test_two="""
def test_both(ehservo_run, ehservo_baseline):
    short = {"simulation.duration_s": 1.0, "metrics.window_s": 1.0}
    for controller in ("C1", "PID"):
        ehservo_baseline.check_metrics(ehservo_run(1, controller=controller, overrides=short), ["rms_e"])
    ehservo_baseline.check_metrics(ehservo_run(1, controller="C1", overrides=short), ["max_abs_e"])
""")
    pytester.runpytest("--ehservo-rebaseline").assert_outcomes(passed=1)
    pytester.runpytest().assert_outcomes(passed=1)
    folder = pytester.path / "baselines" / "test_two"
    assert sorted(p.name for p in folder.iterdir()) == ["test_both.case1_C1.metrics.json",
                                                      "test_both.case1_PID.metrics.json"]
    assert sorted(json.loads((folder / "test_both.case1_C1.metrics.json").read_text())) == ["max_abs_e", "rms_e"]


def test_eventually_and_settles_through_the_plugin_and_a_window_past_the_run(pytester):
    pytester.makepyfile(test_more="""
from ehservo.testing import assert_eventually, assert_settles, assert_always

def test_settles_too_late(ehservo_run):
    run = ehservo_run(1, controller="C1")
    assert_settles(run, "abs_e", "<", 1e-3, within=0.01)

def test_eventually_never(ehservo_run):
    run = ehservo_run(1, controller="PID", overrides={"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    assert_eventually(run, "abs_e", ">", 1.0)

def test_a_check_longer_than_the_run(ehservo_run):
    run = ehservo_run(1, controller="C1", overrides={"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    assert_always(run, "abs_e", "<", 0.01, during=(0.5, 10.0))
""")
    result = pytester.runpytest()
    result.assert_outcomes(failed=3)
    result.stdout.fnmatch_lines([
        "*CheckFailed: FAIL: settles to abs_e < 0.001 within 0.01 s of 0 s, until the end; first failing interval "
        "[[]0.01, *; not settled 0.01 s after 0 s: abs_e = * at t = 0.01 s; it settles at * s",
        "*CheckFailed: FAIL: eventually abs_e > 1 during [[]0, 1[]] s; first failing interval [[]0, 0.9999[]] s;"
        " margin -*never held",
        "*CheckFailed: UNTESTED: always abs_e < 0.01 during [[]0.5, 10[]] s; margin +*; the run covers [[]0, 1[]] s,"
        " not all of the window [[]0.5, 10[]] s",
    ])


def test_a_bad_marker_fails_its_own_test_and_artifacts_that_cannot_be_written_do_not_stop_the_run(pytester):
    pytester.makepyfile(test_bad="""
import pytest

@pytest.mark.ehservo_plants(2, count=0)
def test_no_plants(ehservo_plant):
    pass

@pytest.mark.ehservo_plants(2, count=2, seed=3, vary="friction,mass")
def test_vary_as_a_string(ehservo_plant):
    assert set(ehservo_plant.overrides) == {"plant.viscous_friction_n_s_per_m", "plant.mass_kg"}

def test_fails(ehservo_run):
    ehservo_run(1, overrides={"simulation.duration_s": 0.5, "metrics.window_s": 0.5})
    assert False

def test_after(ehservo_run):
    pass
""")
    (pytester.path / "afile").write_text("not a folder")
    result = pytester.runpytest("--ehservo-artifacts=afile/x")
    result.assert_outcomes(passed=3, errors=1, failed=1)
    result.stdout.fnmatch_lines(["*test_no_plants*@pytest.mark.ehservo_plants: count = 0: must be an integer >= 1*",
                                 "*could not be written to *afile/x/test_bad.py_test_fails*"])


def test_a_relative_artifacts_folder_is_where_pytest_started(pytester):
    pytester.makepyfile(test_cd="""
def test_moves(ehservo_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ehservo_run(1, overrides={"simulation.duration_s": 0.5, "metrics.window_s": 0.5})
    assert False
""")
    result = pytester.runpytest("--ehservo-artifacts=art")
    result.assert_outcomes(failed=1)
    folder = pytester.path / "art" / "test_cd.py_test_moves"
    assert (folder / "verdicts.md").is_file() and str(folder) in result.stdout.str()


def test_the_bus_recorders_wait_looks_at_each_frame_once():
    # It scanned the whole record every 20 ms: thousands of frames a scan kept the emulated VM's CPU busy, and
    # the rig sharing it answered SYNCs periods late (a CI run latched spool_following on that).
    from ehservo.testing.vcan import BusRecorder

    recorder = object.__new__(BusRecorder)  # its socket and recording thread are not needed: the frames only
    recorder.frames = [(0.0, 0x080, b"")] * 1000
    looked_at = []

    def active_rpdo_later():
        time.sleep(0.1)  # a few of the wait's 20 ms rounds first
        recorder.frames.append((1.0, 0x210, b"\x07\x00\x00\x00"))

    threading.Thread(target=active_rpdo_later).start()
    assert recorder.wait_for(lambda f: looked_at.append(f) or f[1] == 0x210, 10.0)
    assert len(looked_at) == 1001
    looked_at.clear()
    assert not recorder.wait_for(lambda f: looked_at.append(f) or False, 0.1)
    assert len(looked_at) == 1001
