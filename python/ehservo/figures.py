"""Figures like the paper's Figures 3-14, drawn from full-rate traces.

Per case (file names ``<stem>_<what>.png``):

tracking    x1d and every controller's x1 (Figures 3, 7, 12)
error       every controller's e with the ±ρ(t) funnel of the primary
            controller (C1), whole run and the metrics window (Figures 4, 8, 13)
control     the primary controller's command u (Figures 5, 9, 14); with the
            valve saturation on, also what reaches the valve
estimates   θ̂1..θ̂4 of the primary controller against the plant's θ, with the
            projection box (Figures 6, 10)
networks    the primary controller's network outputs nn1, nn2
noise       x1_measured − x1 when the scenario has sensor noise (Figure 11)

A figure whose signals the primary controller lacks (a PID has no θ̂) is not
drawn. Everything uses matplotlib's object API on the Agg canvas, so no global
pyplot state or interactive backend is touched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ehservo import _core

DPI = 120
_CH = {name: i for i, name in enumerate(_core.TRACE_CHANNELS)}
_TRUE_STYLE = dict(color="tab:red", linestyle="--", linewidth=1.2)
_BOX_STYLE = dict(color="0.45", linestyle=":", linewidth=1.2)
_REFERENCE_STYLE = dict(color="black", linestyle="--", linewidth=1.4)
_FUNNEL_STYLE = dict(color="tab:gray", linestyle="-", linewidth=1.0)

# θ = [b/m, βe/m, βe·Ci/m, βe·kq/m] (eq. (5)) and their units.
THETA_LABELS = (
    (r"$\theta_1 = b/m$", r"s$^{-1}$"),
    (r"$\theta_2 = \beta_e/m$", r"Pa/kg"),
    (r"$\theta_3 = \beta_e C_i/m$", r"m$^3$/(s$\cdot$kg)"),
    (r"$\theta_4 = \beta_e k_q/m$", r"m$^{5/2}$/(kg$^{1/2}$s$^2$V)"),
)


def channel(trace: np.ndarray, name: str) -> np.ndarray:
    """One column of a trace by its TRACE_CHANNELS name."""
    return np.asarray(trace)[:, _CH[name]]


def legend_label(key: str, label: str) -> str:
    """'C1 (PPNARC)'; just the key when the label says the same."""
    return key if not label or label == key else f"{key} ({label})"


def _colors(keys: Sequence[str]) -> dict:
    palette = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
    return {k: palette[i % len(palette)] for i, k in enumerate(keys)}


def _defined(x: np.ndarray) -> bool:
    return bool(np.isfinite(x).any())


def _peak(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.max(np.abs(x))) if x.size else 0.0


def new_figure(rows: int = 1, cols: int = 1, height: float = 3.6, width: float = 7.5, **kw):
    fig = Figure(figsize=(width, height * rows), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _finish(ax, xlabel: Optional[str] = "time (s)") -> None:
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.grid(True, linewidth=0.4, alpha=0.6)


def save_figure(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


# A line longer than this is drawn as the minimum and maximum of each of DRAWN_BUCKETS stretches of it, in
# time order: at least one stretch per pixel column of a figure (7.5 in at DPI = 900 px), so the same picture,
# in bounded memory. Agg's memory grows with the ink a line lays down: an hour of Case 2's reference at
# 100 Hz, 360,000 points, took 65 MB to draw as 8,000 points and 31 MB as 2,000.
MAX_DRAWN_POINTS = 200_000
DRAWN_BUCKETS = 1_000


def _envelope(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x, y, or their per-bucket min/max envelope when longer than MAX_DRAWN_POINTS."""
    n = min(x.size, y.size)
    if n <= MAX_DRAWN_POINTS:
        return x, y
    edges = np.linspace(0, n, DRAWN_BUCKETS + 1).astype(int)
    keep = np.empty(2 * DRAWN_BUCKETS, dtype=int)
    with np.errstate(invalid="ignore"):
        for b in range(DRAWN_BUCKETS):
            part = y[edges[b]:edges[b + 1]]
            lo, hi = (np.nanargmin(part), np.nanargmax(part)) if np.isfinite(part).any() else (0, 0)
            keep[2 * b], keep[2 * b + 1] = edges[b] + min(lo, hi), edges[b] + max(lo, hi)
    return x[keep], y[keep]


def _plot(ax, x: np.ndarray, y: np.ndarray, *args, **kwargs):
    """ax.plot of a trace channel, through _envelope."""
    return ax.plot(*_envelope(np.asarray(x), np.asarray(y)), *args, **kwargs)



class CaseFigures:
    """The figures of one scenario's runs.

    `results` maps controller key to a SimulationResult (``trace``, ``label``,
    ``diverged``) in the order to draw them; `title` prefixes every figure's
    title ("Case 1"). The primary controller is C1 when it ran, else the first.
    """

    def __init__(self, config: Any, results: Mapping[str, Any], title: str):
        if not results:
            raise ValueError("no results to draw")
        self.config = config
        self.results = dict(results)
        self.title = title
        self.keys = list(self.results)
        self.primary = "C1" if "C1" in self.results else self.keys[0]
        self.colors = _colors(self.keys)
        self.window_s = float(config.metrics_window_s)
        self.duration_s = float(config.duration_s)
        self.settings = config.to_dict()
        # A decimated trace says so in each title (and a long line is drawn as its envelope: _envelope).
        every = max(int(getattr(r, "trace_every", 1)) for r in self.results.values())
        h = float(config.controller_period_s)
        self.caption = (f" (trace: one sample in {every}, every {every * h:g} s; metrics from every sample)"
                        if every > 1 else "")

    # -- helpers -------------------------------------------------------------
    def _trace(self, key: str) -> np.ndarray:
        return np.asarray(self.results[key].trace)

    def _label(self, key: str) -> str:
        r = self.results[key]
        text = legend_label(key, getattr(r, "label", ""))
        return text + (" — diverged" if getattr(r, "diverged", False) else "")

    def _primary_label(self) -> str:
        return legend_label(self.primary, getattr(self.results[self.primary], "label", ""))

    def _reference(self) -> np.ndarray:
        # every run shares the reference; take the longest trace
        return max((self._trace(k) for k in self.keys), key=len)

    def _draw_order(self) -> list:
        # the primary controller last, so it is drawn on top of the others
        return [k for k in reversed(self.keys) if k != self.primary] + [self.primary]

    def _plot_controllers(self, ax, x_name: str, y_name: str, scale: float) -> dict:
        """Every controller's y over x, primary on top; returns {key: line} for the legend."""
        lines = {}
        for k in self._draw_order():
            tr = self._trace(k)
            (lines[k],) = _plot(ax, channel(tr, x_name), scale * channel(tr, y_name), color=self.colors[k],
                                  linewidth=1.3 if k == self.primary else 0.9, label=self._label(k))
        return lines

    def _legend(self, ax, first: list, lines: dict) -> None:
        """One legend under the axes, so it hides no curve."""
        handles = first + [lines[k] for k in self.keys]
        ax.legend(handles, [h.get_label() for h in handles], loc="upper center", bbox_to_anchor=(0.5, -0.2),
                  fontsize=8, ncol=min(len(handles), 4), frameon=False)

    # -- figures -------------------------------------------------------------
    def tracking(self, path: Path) -> Path:
        ref = self._reference()
        fig, axes = new_figure()
        ax = axes[0, 0]
        (desired,) = _plot(ax, channel(ref, "t_s"), 1e3 * channel(ref, "x1d_m"), label=r"$x_{1d}$ (desired)",
                             zorder=5, **_REFERENCE_STYLE)
        lines = self._plot_controllers(ax, "t_s", "x1_m", 1e3)
        ax.set_ylabel(r"position $x_1$ (mm)")
        fig.suptitle(f"{self.title}: position tracking" + self.caption)
        ax.set_xlim(0, self.duration_s)
        self._legend(ax, [desired], lines)
        _finish(ax)
        return save_figure(fig, path)

    def _diverged(self, key: str) -> bool:
        return bool(getattr(self.results[key], "diverged", False))

    def _end_of(self, key: str) -> float:
        """When the run of `key` ended: the end of its last sample (a diverged run's at its divergence)."""
        if self._diverged(key):
            return float(self.results[key].diverged_at_s) + float(self.config.controller_period_s)
        return self.duration_s

    def _window_of(self, key: str, t: np.ndarray) -> np.ndarray:
        """The metrics window of one run: its last window_s (a diverged run's last before it stopped)."""
        h = float(self.config.controller_period_s)
        return t >= self._end_of(key) - self.window_s - 0.5 * h

    def error(self, path: Path) -> Path:
        """Whole run with the funnel; below, one row per controller over its metrics window.

        The controllers' errors differ by orders of magnitude (a PID's mm against
        C1's µm), so each row of the window has its own scale. A diverged run's
        window is its last window_s before it stopped, as in the metrics.
        """
        n = len(self.keys)
        fig = Figure(figsize=(7.5, 3.4 + 1.35 * n), dpi=DPI, layout="constrained")
        FigureCanvasAgg(fig)
        grid = fig.add_gridspec(n + 1, 1, height_ratios=[3.0] + [1.35] * n)
        whole = fig.add_subplot(grid[0])
        prim = self._trace(self.primary)
        t_p, rho = channel(prim, "t_s"), channel(prim, "rho_m")
        has_funnel = _defined(rho)
        first = []
        if has_funnel:
            first += _plot(whole, t_p, 1e3 * rho, label=f"$\\pm\\rho(t)$ of {self._primary_label()}",
                                **_FUNNEL_STYLE)
            _plot(whole, t_p, -1e3 * rho, **_FUNNEL_STYLE)
        lines = self._plot_controllers(whole, "t_s", "e_m", 1e3)
        self._legend(whole, first, lines)
        whole.set_xlim(0, self.duration_s)
        whole.set_ylabel("$e$ (mm)")
        fig.suptitle(f"{self.title}: tracking error $e = x_1 - x_{{1d}}$" + self.caption)
        # keep a diverged run from flattening everything else
        bounded = [1.15 * _peak(rho)] + [_peak(channel(self._trace(k), "e_m")) for k in self.keys
                                          if not self._diverged(k)]
        if any(self._diverged(k) for k in self.keys) and max(bounded) > 0:
            whole.set_ylim(-1.1e3 * max(bounded), 1.1e3 * max(bounded))
            whole.set_title("diverged runs leave the axis", loc="right", fontsize=7, color="0.3")
        _finish(whole)

        any_diverged = any(self._diverged(k) for k in self.keys)
        rho_inf = self.config.settle_bound_m
        funnel_of = f"$\\pm\\rho$ of {self._primary_label()}"
        top = None
        for row, k in enumerate(self.keys):
            ax = fig.add_subplot(grid[row + 1], sharex=None if any_diverged else top)
            top = top or ax
            tr = self._trace(k)
            t = channel(tr, "t_s")
            sel = self._window_of(k, t)
            e = 1e6 * channel(tr, "e_m")[sel]
            own = k == self.primary and has_funnel and rho_inf is not None
            peak = _peak(e)
            if own:  # its own panel keeps ±ρ∞ in view, however far inside it the error stays
                peak = max(peak, 1e6 * rho_inf / 1.1)
            if has_funnel:  # whose funnel it is, named in the legend where it is in view: the primary's
                w = (t_p >= t[sel][0]) & (t_p <= t[sel][-1]) if sel.any() else np.zeros_like(t_p, dtype=bool)
                in_view = w.any() and np.nanmin(1e6 * rho[w]) < 1.25 * peak
                label = (f"{funnel_of} ($\\rho_\\infty$ = {1e6 * rho_inf:g} $\\mu$m)" if own
                         else funnel_of if in_view else None)
                _plot(ax, t_p[w], 1e6 * rho[w], label=label, **_FUNNEL_STYLE)
                _plot(ax, t_p[w], -1e6 * rho[w], **_FUNNEL_STYLE)
            _plot(ax, t[sel], e, color=self.colors[k], linewidth=0.9, label=self._label(k))
            if peak > 0:
                ax.set_ylim(-1.25 * peak, 1.25 * peak)
            if sel.any():
                ax.set_xlim(max(0.0, self._end_of(k) - self.window_s), self._end_of(k))
            ax.legend(loc="upper right", fontsize=7, framealpha=0.9, handlelength=1.0)
            ax.set_ylabel(r"$e$ ($\mu$m)")
            if row == 0:
                ax.set_title(f"the last {self.window_s:g} s (metrics window), each controller on its own scale"
                             + (f"; grey: {funnel_of} where in range" if has_funnel else ""), fontsize=9)
            last = row == n - 1
            _finish(ax, "time (s)" if last or any_diverged else None)
            if not (last or any_diverged):
                ax.tick_params(labelbottom=False)
        return save_figure(fig, path)

    def control(self, path: Path) -> Path:
        """u of the primary controller. When a few early samples dwarf the rest (a
        start-up spike), the axis is fitted to the rest and the spike is noted."""
        prim = self._trace(self.primary)
        t, u = channel(prim, "t_s"), channel(prim, "u")
        fig, axes = new_figure()
        ax = axes[0, 0]
        valve = self.settings.get("plant", {}).get("valve", {})
        _plot(ax, t, u, color=self.colors[self.primary], linewidth=0.8, label=f"$u$ of {self._primary_label()}")
        typical = _peak(u[t >= self.duration_s - self.window_s])
        if valve.get("saturation"):
            limit = float(valve.get("saturation_v", 0.0))
            _plot(ax, t, channel(prim, "u_valve"), color="tab:red", linewidth=0.8, alpha=0.8,
                    label=f"$u$ at the valve (saturation $\\pm${limit:g} V)")
            for sign in (1, -1):
                ax.axhline(sign * limit, **_BOX_STYLE)
            typical = max(typical, limit)
        peak = _peak(u)
        if typical > 0 and peak > 5 * typical:
            ax.set_ylim(-1.3 * typical, 1.3 * typical)
            outside = np.abs(u) > 1.3 * typical
            k = int(np.nanargmax(np.abs(u)))
            rows = "samples" if not self.caption else "trace rows"
            ax.set_title(f"off the axis: {int(outside.sum())} {rows}, up to |u| = {peak:.3g} V at t = {t[k]:.4g} s",
                         loc="right", fontsize=7, color="0.3")
        ax.set_ylabel("control input $u$ (V)")
        fig.suptitle(f"{self.title}: control input of {self._primary_label()}" + self.caption)
        ax.set_xlim(0, self.duration_s)
        handles = ax.get_lines()[:2] if valve.get("saturation") else ax.get_lines()[:1]
        fig.legend(handles, [h.get_label() for h in handles], loc="outside lower center", fontsize=8, ncol=2,
                   frameon=False)
        _finish(ax)
        return save_figure(fig, path)

    def has_estimates(self) -> bool:
        return _defined(channel(self._trace(self.primary), "theta1_hat"))

    def estimates(self, path: Path) -> Path:
        """θ̂1..θ̂4 with the true θ and the projection box.

        θ̂(0) may lie far outside the box (the paper's does); an axis spanning it
        would squash the box to a line, so each axis covers the box, θ and the
        estimate after the first 2 % of the run, and says what it leaves out.
        """
        prim = self._trace(self.primary)
        t = channel(prim, "t_s")
        theta_true = np.asarray(self.config.theta_true, dtype=float)
        lo = np.asarray(self.config.theta_min, dtype=float)
        hi = np.asarray(self.config.theta_max, dtype=float)
        fig, axes = new_figure(2, 2, height=2.9, width=9.0)
        handles = []
        for i, ax in enumerate(axes.flat):
            name, unit = THETA_LABELS[i]
            # scale in the unit, not as an offset text that would collide with the titles
            exponent = int(np.floor(np.log10(abs(hi[i])))) if hi[i] != 0 else 0
            if -2 <= exponent <= 3:
                exponent = 0
            scale = 10.0 ** -exponent
            if exponent:
                unit = f"$10^{{{exponent}}}$ {unit}"
            est = channel(prim, f"theta{i + 1}_hat")
            handles = _plot(ax, t, scale * est, color="tab:blue", linewidth=1.2,
                              label=f"estimate of {self._primary_label()}")
            handles.append(ax.axhline(scale * theta_true[i], label=r"true $\theta$", **_TRUE_STYLE))
            handles.append(ax.axhline(scale * lo[i], label="projection box", **_BOX_STYLE))
            ax.axhline(scale * hi[i], **_BOX_STYLE)
            self._fit_estimate_axis(ax, t, scale * est, [scale * lo[i], scale * hi[i], scale * theta_true[i]],
                                    1.0 / scale)
            ax.set_title(name, fontsize=10, loc="left")
            ax.set_ylabel(unit)
            ax.set_xlim(0, self.duration_s)
            _finish(ax, "time (s)" if i >= 2 else None)
        fig.suptitle(f"{self.title}: parameter estimates of {self._primary_label()}" + self.caption)
        fig.legend(handles, [h.get_label() for h in handles], loc="outside lower center", ncol=3, fontsize=8)
        return save_figure(fig, path)

    def _fit_estimate_axis(self, ax, t: np.ndarray, est: np.ndarray, fixed: list, unscale: float) -> None:
        late = est[(t >= 0.02 * self.duration_s) & np.isfinite(est)]
        values = np.concatenate([np.asarray(fixed, dtype=float), late])
        lo, hi = float(values.min()), float(values.max())
        pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
        lo, hi = lo - pad, hi + pad
        ax.set_ylim(lo, hi)
        off = np.isfinite(est) & ((est < lo) | (est > hi))
        if off.any():
            last = float(t[np.flatnonzero(off)[-1]])
            ax.set_title(f"off the axis until t = {last:.3g} s, from {unscale * est[0]:.3g}", loc="right", fontsize=7,
                         color="0.3")

    def has_networks(self) -> bool:
        prim = self._trace(self.primary)
        return _defined(channel(prim, "nn1_m_s2")) or _defined(channel(prim, "nn2_m_s3"))

    def networks(self, path: Path) -> Path:
        prim = self._trace(self.primary)
        t = channel(prim, "t_s")
        fig, axes = new_figure(2, 1, height=2.8)
        for ax, name, label, unit in (
            (axes[0, 0], "nn1_m_s2", "output of network 1", r"m/s$^2$"),
            (axes[1, 0], "nn2_m_s3", "output of network 2", r"m/s$^3$"),
        ):
            _plot(ax, t, channel(prim, name), color=self.colors[self.primary], linewidth=1.0,
                    label=self._primary_label())
            ax.set_title(label, fontsize=10, loc="left")
            ax.set_ylabel(f"{name.split('_')[0]} ({unit})")
            ax.set_xlim(0, self.duration_s)
            _finish(ax)
        fig.suptitle(f"{self.title}: network outputs of {self._primary_label()}" + self.caption)
        return save_figure(fig, path)

    def has_noise(self) -> bool:
        noise = self.settings.get("plant", {}).get("position_noise", {})
        return bool(noise.get("enabled"))

    def noise(self, path: Path) -> Path:
        prim = self._trace(self.primary)
        t = channel(prim, "t_s")
        n = channel(prim, "x1_measured_m") - channel(prim, "x1_m")
        settings = self.settings.get("plant", {}).get("position_noise", {})
        fig, axes = new_figure()
        ax = axes[0, 0]
        _plot(ax, t, 1e6 * n, color="tab:blue", linewidth=0.4)
        ax.set_ylabel(r"$x_{1,\mathrm{measured}} - x_1$ ($\mu$m)")
        fig.suptitle(f"{self.title}: position-sensor noise (run of {self._primary_label()})" + self.caption)
        ax.set_xlim(0, self.duration_s)
        finite = n[np.isfinite(n)]
        text = f"sample std {1e6 * float(np.std(finite)):.1f} $\\mu$m" if finite.size else ""
        power, ts = settings.get("power_m2_s"), settings.get("sample_time_s")
        if power and ts:
            text += f"\nexpected $\\sqrt{{P/T_s}}$ = {1e6 * (float(power) / float(ts)) ** 0.5:.1f} $\\mu$m"
        if text:
            ax.text(0.01, 0.97, text, transform=ax.transAxes, va="top", fontsize=8,
                    bbox=dict(facecolor="white", alpha=0.85, edgecolor="0.7"))
        _finish(ax)
        return save_figure(fig, path)

    # -- all -----------------------------------------------------------------
    def plan(self) -> list[tuple[str, Callable[[Path], Path]]]:
        """(suffix, drawing function) of every figure this case has."""
        items: list[tuple[str, Callable[[Path], Path]]] = [
            ("tracking", self.tracking),
            ("error", self.error),
            ("control", self.control),
        ]
        if self.has_estimates():
            items.append(("estimates", self.estimates))
        if self.has_networks():
            items.append(("networks", self.networks))
        if self.has_noise():
            items.append(("noise", self.noise))
        return items

    def write_all(self, out_dir: Path, stem: str) -> list[Path]:
        """Draws every figure of plan() as out_dir/<stem>_<suffix>.png; returns the paths."""
        return [draw(Path(out_dir) / f"{stem}_{suffix}.png") for suffix, draw in self.plan()]


def write_case_figures(config: Any, results: Mapping[str, Any], out_dir: Path, stem: str,
                       title: str) -> list[Path]:
    """All figures of one scenario's runs (see CaseFigures); returns the written paths."""
    return CaseFigures(config, results, title).write_all(Path(out_dir), stem)
