"""What a failing closed-loop test leaves behind, one folder per test:

    verdicts.md                    every assessment of the test, its outcome, margin and interval
    check<j>_<signal>.png          each assessment that did not pass: the checked signal, its bound, the window,
                                   the failing interval shaded and the worst sample marked
    run<i>_<label>/trace.parquet   each run's signals (t first)
    run<i>_<label>/scenario.toml   the scenario as run (a rig run: the rig's scenario; rig.toml the rig file)
    run<i>_<label>/metrics.json    its metrics
    run<i>_<label>/bus.asc         a rig run's CAN log; a vcan run also keeps ehservo-rt's telemetry.csv
    run<i>_<label>.png             each run's |e| (and ρ), when the test failed with no assessment to draw
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from ehservo.testing.assessments import Outcome, Verdict
from ehservo.testing.runs import ClosedLoopRun, file_name


def _json_value(v):
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    return v


def _write_run(folder: Path, run: ClosedLoopRun) -> None:
    import pyarrow.parquet as pq
    folder.mkdir(parents=True)
    pq.write_table(run.trace_table(), folder / "trace.parquet", compression="zstd")
    (folder / "scenario.toml").write_text(run.scenario_text, encoding="utf-8")
    (folder / "metrics.json").write_text(json.dumps(_json_value(run.metrics), indent=1, default=str) + "\n",
                                         encoding="utf-8")
    if run.can_log is not None and Path(run.can_log).is_file():
        shutil.copyfile(run.can_log, folder / "bus.asc")
    for name, path in run.files.items():
        if Path(path).is_file():
            shutil.copyfile(path, folder / name)


def _figure(**kwargs):
    """A figure drawn by Agg directly: pyplot's backend, the user's, is left as it was."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def verdict_figure(run: ClosedLoopRun, v: Verdict):
    """The figure of one check: the signal, its bound (a number, another signal or a state), the window's
    edges, the first failing interval shaded, the worst sample marked; a response's trigger above."""
    trigger = v.extra.get("trigger")
    fig = _figure(figsize=(9, 5.5 if trigger else 3.6))
    axes = fig.subplots(2 if trigger else 1, 1, sharex=True, squeeze=False)
    ax = axes[-1][0]
    t, x = run.signal(v.signal)
    numeric = x.dtype.kind in "fiub"
    bound_is_signal = isinstance(v.bound, str) and v.bound in run.signal_names()
    if numeric:
        ax.plot(t, x, lw=0.9, label=v.signal)
    else:  # states by name, one level each; the bound's state among them even where the run never had it
        names = np.unique(np.concatenate([x, [v.bound] if isinstance(v.bound, str) and not bound_is_signal else []]))
        ax.plot(t, np.searchsorted(names, x), lw=0.9, label=v.signal)
        ax.set_yticks(range(len(names)), names)
    if bound_is_signal:
        ax.plot(t, run.signal(v.bound)[1], color="tab:red", lw=0.9, ls="--", label=v.bound)
    elif isinstance(v.bound, (int, float)) and numeric:
        ax.axhline(float(v.bound), color="tab:red", lw=0.9, ls="--", label=f"bound {v.op} {v.bound:.4g}")
    elif isinstance(v.bound, str) and not numeric:
        ax.axhline(float(np.searchsorted(names, v.bound)), color="tab:red", lw=0.9, ls="--",
                   label=f"bound {v.op} {v.bound}")
    if v.during is not None:
        for edge in v.during:
            ax.axvline(edge, color="0.5", lw=0.6, ls=":")
    if v.interval is not None:
        for a in axes[:, 0]:
            a.axvspan(v.interval[0], max(v.interval[1], v.interval[0] + (t[1] - t[0] if len(t) > 1 else 0)),
                      color="tab:red", alpha=0.2, label="first failing interval" if a is ax else None)
    if v.worst_t is not None and numeric:
        k = int(np.argmin(np.abs(t - v.worst_t)))
        ax.plot([t[k]], [x[k]], "o", color="tab:red", ms=4, label=f"worst, margin {v.margin:+.3g}")
    if trigger:
        tt, trig = run.signal(trigger)
        top = axes[0][0]
        top.plot(tt, trig if trig.dtype.kind in "fiub" else np.unique(trig, return_inverse=True)[1], lw=0.9,
                 color="tab:purple", label=f"trigger: {trigger}")
        for te in v.extra.get("edges", []):
            top.axvline(te, color="tab:purple", lw=0.6, ls=":")
        top.legend(loc="best", fontsize=8)
        top.grid(alpha=0.3)
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    axes[0][0].set_title(f"{v.outcome.value}: {v.check}", fontsize=9)
    fig.tight_layout()
    return fig


def _plot_verdict(path: Path, run: ClosedLoopRun, v: Verdict) -> Path:
    verdict_figure(run, v).savefig(path, dpi=110)
    return path


def _plot_run(path: Path, run: ClosedLoopRun) -> Path:
    fig = _figure(figsize=(9, 3.6))
    ax = fig.subplots()
    t, e = run.signal("abs_e")
    ax.plot(t, e, lw=0.9, label="|e|")
    rho = run.signal("rho")[1]
    if np.isfinite(rho).any():
        ax.plot(t, rho, color="tab:red", lw=0.9, ls="--", label="ρ")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.set_title(run.label, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def remove_stale(directory: Path) -> None:
    """Removes an earlier session's folder of this test, and only such a folder (it has verdicts.md)."""
    if (directory / "verdicts.md").is_file():
        shutil.rmtree(directory)
    elif directory.exists() and any(directory.iterdir()):
        raise FileExistsError(f"{directory} exists and is not a folder of ehservo artifacts: not touching it")


def write_artifacts(directory: Path, runs: Sequence[ClosedLoopRun], verdicts: Sequence[tuple]) -> list[Path]:
    """Writes the folder of one failing test (replacing an earlier one of the same test); returns the figures."""
    remove_stale(directory)
    directory.mkdir(parents=True)
    folders = {}
    for i, run in enumerate(runs):
        folders[id(run)] = directory / f"run{i}_{file_name(run.label)}"
        _write_run(folders[id(run)], run)
    figures = []
    lines = ["# Assessments", ""]
    for j, (run, v) in enumerate(verdicts):
        lines.append(f"- {run.label}: {v}")
        if v.outcome is not Outcome.PASS:
            figures.append(_plot_verdict(directory / f"check{j}_{file_name(v.signal)}.png", run, v))
    if not verdicts:
        lines.append("(none: the test failed outside the assessments)")
    if not figures:
        figures = [_plot_run(directory / f"run{i}_{file_name(run.label)}.png", run) for i, run in enumerate(runs)]
    (directory / "verdicts.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return figures
