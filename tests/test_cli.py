"""The ehservo command line: reproduce's outputs, simulate --set, and bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ehservo
from ehservo import cli, figures, report
from ehservo.metrics import METRIC_KEYS, RUN_KEYS

CHECKOUT = Path(__file__).resolve().parents[1]

CASE1 = str(ehservo.case_path(1))
CASE2 = str(ehservo.case_path(2))


def read_csv(path):
    """(comment lines, column names, data) of a traces CSV."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    comments = [line for line in lines if line.startswith("#")]
    names = lines[len(comments)].split(",")
    data = np.genfromtxt(path, delimiter=",", comments="#", skip_header=len(comments) + 1)
    return comments, names, np.atleast_2d(data)


@pytest.fixture(scope="module")
def case2_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    capture = tmp_path_factory.mktemp("stdout") / "stdout.txt"
    saved = sys.stdout
    with open(capture, "w", encoding="utf-8") as f:
        sys.stdout = f
        try:
            code = cli.main(["reproduce", "--case", "2", "--out", str(out)])
        finally:
            sys.stdout = saved
    return code, out, capture.read_text(encoding="utf-8")


def test_reproduce_case2_json_schema(case2_run):
    code, out, _ = case2_run
    assert code == 0
    config = ehservo.load_case(2)
    doc = json.loads((out / "case2.json").read_text(encoding="utf-8"))
    assert list(doc) == ["case", "controllers"]
    assert doc["case"] == 2
    assert list(doc["controllers"]) == list(config.controller_keys)
    for key, record in doc["controllers"].items():
        assert list(record) == ["label", *METRIC_KEYS, *RUN_KEYS]
        # the window the statistics cover, and the whole run's max|e|, travel with the record
        assert record["window_end_s"] == config.duration_s
        assert record["window_start_s"] == config.duration_s - config.to_dict()["metrics"]["window_s"]
        assert record["run_max_abs_e"] >= record["max_abs_e"]
        assert record["label"] == config.label(key)
        assert record["diverged"] is False
        for metric in METRIC_KEYS[:7]:
            assert isinstance(record[metric], float)
        assert record["funnel_violation_share"] is None or 0.0 <= record["funnel_violation_share"] <= 1.0
        assert record["settle_time_s"] is None or 0.0 <= record["settle_time_s"] <= config.duration_s
    assert doc["controllers"]["C1"]["label"] == "PPNARC"
    assert doc["controllers"]["PID"]["funnel_violation_share"] is None


def test_reproduce_case2_files(case2_run):
    _, out, stdout = case2_run
    names = sorted(p.name for p in out.iterdir())
    for suffix in ("tracking", "error", "control", "estimates", "networks"):
        assert f"case2_{suffix}.png" in names
    assert "case2_noise.png" not in names  # Case 2 has no sensor noise
    assert not [n for n in names if n.startswith(".")]  # no staging left behind
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    comments, columns, data = read_csv(out / "case2_traces.csv")
    keys = ehservo.load_case(2).controller_keys
    assert columns == ["t_s", "x1d_m"] + [f"{k}_{c}" for k in keys for c in ("x1_m", "e_m", "u", "rho_m")]
    assert data.shape[1] == len(columns)
    assert data.shape[0] <= cli.MAX_CSV_ROWS
    assert any("one row per 5 controller samples" in c for c in comments)
    assert np.all(np.diff(data[:, 0]) > 0)
    assert np.isnan(data[:, columns.index("PID_rho_m")]).all()

    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert "## Case 2" in summary and "(case2_error.png)" in summary
    assert "| C1 | PPNARC |" in summary
    # the printed table: a header and one row per controller
    for key in keys:
        assert any(line.startswith(f"{key} ") for line in stdout.splitlines())
        row = next(line for line in stdout.splitlines() if line.startswith(f"{key} "))
        assert "n/a" not in row.split()[-1]  # the last column, run max|e|, has its value
    assert "max|e|" in stdout
    assert "  max|e| … RMS u over the window [5, 10) s; |e|>=rho, settle and run max|e| over the whole run\n" in stdout
    assert "over the window [5, 10) s" in summary


def test_table_formatting():
    metrics = {"label": "PPNARC", "max_abs_e": 1.2345e-5, "mean_e": -2e-7, "mean_abs_e": 1e-6, "rms_e": 2e-6,
               "std_e": 2e-6, "max_abs_u": 1.5, "rms_u": 0.5, "funnel_violation_share": None,
               "settle_time_s": None, "diverged": True}
    table = report.format_table({"C1": metrics}, title="Case 9")
    lines = table.splitlines()
    assert lines[0] == "Case 9"
    assert "1.23e-05" in lines[-1] and "-2.00e-07" in lines[-1] and "n/a" in lines[-1]
    assert lines[-1].endswith("DIVERGED")
    assert lines[1] == "max|e| … RMS u over the metrics window; |e|>=rho, settle and run max|e| over the whole run"
    assert len({len(lines[2]), len(lines[4])}) == 1  # titles and rule line up
    windowed = {"C1": {**metrics, "window_start_s": 5.0, "window_end_s": 10.0},
                "PID": {**metrics, "window_start_s": 2.5, "window_end_s": 7.5}}
    assert "each run's window (C1: [5, 10) s, PID: [2.5, 7.5) s)" in report.format_table(windowed)


def test_simulate_with_set(tmp_path, capsys):
    out = tmp_path / "sim"
    code = cli.main(["simulate", CASE2, "--controller", "C1", "--out", str(out),
                     "--set", "simulation.duration_s=6.0", "--set", "metrics.window_s=2.0",
                     "--set", "controllers.C1.k1=60.0"])
    assert code == 0
    assert "overrides simulation.duration_s=6.0" in capsys.readouterr().out
    doc = json.loads((out / "case2.json").read_text(encoding="utf-8"))
    assert doc["overrides"] == {"simulation.duration_s": 6.0, "metrics.window_s": 2.0, "controllers.C1.k1": 60.0}
    assert list(doc["controllers"]) == ["C1"]
    _, columns, data = read_csv(out / "case2_traces.csv")
    assert columns[:2] == ["t_s", "x1d_m"] and len(columns) == 6
    # 6 s at 1e-4 s: 60000 samples, every 3rd kept
    assert data.shape[0] == 20000
    assert 5.99 < data[-1, 0] < 6.0
    assert (out / "case2_summary.md").exists() and (out / "case2_estimates.png").exists()


BAD_INPUT = [
    (["reproduce", "--case", "4"], "argument --case: invalid choice"),
    (["reproduce", "--case", "one"], "'one'"),
    (["simulate", "MISSING"], "scenario file not found"),
    (["simulate", CASE1, "--controller", "C9"], "no controller 'C9'"),
    (["simulate", CASE1, "--set", "simulation.duration_s"], "bad --set 'simulation.duration_s'"),
    (["simulate", CASE1, "--set", "simulation.duration_s=abc"], "is not a TOML value"),
    (["simulate", CASE1, "--set", "=1.0"], "bad --set '=1.0'"),
    (["simulate", CASE1, "--set", "simulation.duration_s={a = 1}"], "cannot override"),
    (["simulate", CASE1, "--set", "simulation.bogus_s=1.0"], "simulation.bogus_s"),
    (["simulate", CASE1, "--set", "simulation.duration_s=-1.0"], "simulation.duration_s"),
    (["simulate", CASE1, "--trace-every", "0"], "--trace-every 0: must be at least 1"),
    (["simulate", CASE1, "--trace-every", "x"], "argument --trace-every: invalid int value"),
    (["simulate", CASE1, "--trace-every", "5", "--no-trace"], "not allowed with argument"),
    (["reproduce", "--case", "2", "--no-trace", "--trace-every", "5"], "not allowed with argument"),
    # 1e9 samples of 26 channels for each of Case 2's five controllers: refused before any run.
    (["simulate", CASE2, "--set", "simulation.duration_s=1e5"], "would need 1.04 TB"),
]


@pytest.mark.parametrize("argv, message", BAD_INPUT, ids=[" ".join(a[2:] or a) for a, _ in BAD_INPUT])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    argv = [str(tmp_path / "missing.toml") if a == "MISSING" else a for a in argv]
    code = cli.main(argv + ["--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    assert message in captured.err
    assert captured.err.startswith("ehservo: error: ")
    assert captured.out == ""
    assert not out.exists()


def test_usage_errors_are_one_line(tmp_path, capsys):
    for argv in (["reproduce", "--case", "4", "--out", str(tmp_path)], ["reproduce"], [],
                 ["simulate", str(tmp_path / "none.toml"), "--out", str(tmp_path)]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, err


def test_config_error_lists_every_issue(tmp_path, capsys):
    text = Path(CASE1).read_text(encoding="utf-8")
    broken = text.replace("k1 = 18.0", "k1 = -18.0").replace("rho0_m = 0.01", "rho0_m = -0.01")
    assert broken != text
    path = tmp_path / "broken.toml"
    path.write_text(broken, encoding="utf-8")
    code = cli.main(["simulate", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    issues = [line for line in err.splitlines() if line.startswith("  ")]
    assert any("controllers.C1.k1" in line for line in issues)
    assert any("rho0_m" in line for line in issues)
    assert err.splitlines()[0] == f"ehservo: error: {len(issues)} problems in {path}:"
    assert not (tmp_path / "out").exists()


def test_out_is_a_file(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("keep", encoding="utf-8")
    assert cli.main(["reproduce", "--case", "1", "--out", str(target)]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert target.read_text(encoding="utf-8") == "keep"


def test_failure_while_running_leaves_no_files(tmp_path, monkeypatch, capsys):
    def broken(*args, **kwargs):
        raise RuntimeError("figure failed")

    monkeypatch.setattr(figures, "write_case_figures", broken)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="figure failed"):
        cli.main(["simulate", CASE2, "--controller", "PID", "--out", str(out)])
    capsys.readouterr()
    assert list(out.iterdir()) == []


def test_python_dash_m(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "ehservo", "reproduce", "--case", "7", "--out", str(tmp_path)],
                         capture_output=True, text=True, check=False)
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ehservo: error: argument --case: invalid choice")
    assert "'7'" in lines[0] and "all" in lines[0]
    ok = subprocess.run([sys.executable, "-m", "ehservo", "--help"], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and "reproduce" in ok.stdout and "simulate" in ok.stdout


def test_trace_every_decimates_the_trace_csv_and_figures_but_not_the_metrics(tmp_path, capsys):
    common = ["simulate", CASE2, "--controller", "C1", "--set", "simulation.duration_s=6.0"]
    assert cli.main(common + ["--out", str(tmp_path / "full")]) == 0
    assert cli.main(common + ["--trace-every", "100", "--out", str(tmp_path / "every100")]) == 0
    capsys.readouterr()
    full = json.loads((tmp_path / "full" / "case2.json").read_text(encoding="utf-8"))
    decimated = json.loads((tmp_path / "every100" / "case2.json").read_text(encoding="utf-8"))
    assert decimated["controllers"] == full["controllers"]  # max |e| from the stream, never the decimated trace
    assert decimated["overrides"]["simulation.trace_every"] == 100
    comments, _, data = read_csv(tmp_path / "every100" / "case2_traces.csv")
    assert data.shape[0] == 600  # 60000 samples, one row in 100
    assert any("one row per 100 controller samples" in c for c in comments)
    assert np.allclose(np.diff(data[:, 0]), 0.01)
    assert (tmp_path / "every100" / "case2_error.png").exists()
    summary = (tmp_path / "every100" / "case2_summary.md").read_text(encoding="utf-8")
    assert "one row per 100 controller samples" in summary


def test_no_trace_writes_metrics_only(tmp_path, capsys):
    out = tmp_path / "none"
    assert cli.main(["simulate", CASE2, "--controller", "C1", "--no-trace", "--set", "simulation.duration_s=6.0",
                     "--out", str(out)]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["case2.json", "case2_summary.md"]
    record = json.loads((out / "case2.json").read_text(encoding="utf-8"))["controllers"]["C1"]
    assert isinstance(record["max_abs_e"], float)
    assert "No trace kept" in (out / "case2_summary.md").read_text(encoding="utf-8")


def test_the_trace_figures_say_they_are_decimated(monkeypatch, tmp_path):
    config = ehservo.load_case(2, {"simulation.duration_s": 6.0})
    titles = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: titles.append(fig._suptitle.get_text()) or path)
    figures.CaseFigures(config, {"C1": ehservo.simulate(config, "C1", trace_every=10)}, "Case 2").write_all(
        tmp_path, "x")
    assert titles and all("one sample in 10, every 0.001 s; metrics from every sample" in t for t in titles)
    titles.clear()
    figures.CaseFigures(config, {"C1": ehservo.simulate(config, "C1")}, "Case 2").write_all(tmp_path, "x")
    assert titles and not any("one sample in" in t for t in titles)


def test_a_diverged_row_off_the_decimation_grid_is_left_out_of_the_csv(tmp_path, capsys):
    """Case 2 at 2 ms: C1 diverges at 0.018 s, sample 9, which one row in 7 does not keep."""
    out = tmp_path / "div"
    assert cli.main(["simulate", CASE2, "--controller", "C1", "--controller", "PID", "--trace-every", "7",
                     "--set", "simulation.controller_period_s=2e-3", "--out", str(out)]) == 0
    capsys.readouterr()
    _, columns, data = read_csv(out / "case2_traces.csv")
    e = data[:, columns.index("C1_e_m")]
    last = int(np.flatnonzero(~np.isnan(e))[-1])
    assert data[last, 0] == pytest.approx(0.014)  # sample 7, the last on the grid before sample 9
    assert np.allclose(np.diff(data[:, 0]), 0.014)


def test_reproduce_names_the_scenario_file_of_the_checkout_it_ran(case2_run):
    _, _, stdout = case2_run
    assert f"  scenario {CHECKOUT / 'firmware_config' / 'cases' / 'case2.toml'}\n" in stdout


@pytest.fixture
def edited_case3():
    """The checkout's case3.toml with its duration edited, put back however the test ends. Each version is
    written beside it and renamed over it, so no reader ever sees half a file."""
    path = CHECKOUT / "firmware_config" / "cases" / "case3.toml"
    original = path.read_bytes()
    assert b"\nduration_s = 10.0 " in original

    def put(data: bytes) -> None:
        partial = path.with_name(".case3.toml.partial")
        partial.write_bytes(data)
        os.replace(partial, path)

    try:
        put(original.replace(b"\nduration_s = 10.0 ", b"\nduration_s = 7.25 ", 1))
        yield path
    finally:
        put(original)


@pytest.mark.alone  # a test on another worker loading case 3 meanwhile would read the edit
def test_an_edited_scenario_of_the_checkout_is_what_a_case_number_runs(edited_case3):
    # .venv holds the checkout, editable (scripts/setup.sh): a case number reads the working tree, not a copy
    # installed at set-up; a new interpreter, as a user's next command would be
    shown = subprocess.run([sys.executable, "-c", "import ehservo; c = ehservo.load_case(3); "
                            "print(c.source, c.to_dict()['simulation']['duration_s'])"],
                           capture_output=True, text=True, check=True, cwd="/")
    assert shown.stdout.split() == [str(edited_case3), "7.25"]
