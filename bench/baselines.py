"""Reference baselines for the Case 2 closed loop, written without ehservo.

The same Case 2 loop (plant, PPNARC controller C1, sampled-data loop) written
the way a user without ehservo would write it:

* ``run_numpy_rk4(duration_s)``: the controller in plain Python/NumPy and the
  plant advanced by a plain fixed-step classic RK4 loop with exactly
  ehservo's steps (``plant_substeps`` RK4 steps per controller period, u held
  over the period).
* ``run_scipy(duration_s)``: the same controller, the plant advanced by
  ``scipy.integrate.solve_ivp`` once per controller period (u held over
  [t_k, t_k + h]), method "RK45", ``SCIPY_RTOL`` / ``SCIPY_ATOL`` below.

Both return ``(t, e)``: the sample times t_k = k·h and the true error
e = x1 − x1d at each sample, as ehservo's trace column ``e_m``.

Equation for equation these copy the C++ headers under
cpp/include/ehservo/ (asymmetric_cylinder.hpp, reference_trajectory.hpp,
performance_function.hpp, error_transformation.hpp, first_order_filter.hpp,
slnn.hpp, discontinuous_projection.hpp, adaptive_robust_law.hpp,
cylinder_model.hpp, ppnarc.hpp, simulator.hpp), including the order of the
floating-point operations where that is cheap to keep, so that the RK4
baseline reproduces ehservo's trace to round-off. Every number comes from
``ehservo.load_case(2).to_dict()``; ehservo is used for nothing else.

Only what Case 2 uses is implemented: spool dynamics, dead zone, saturation,
rig friction, end stops, position noise, input delay and the barrier error
transformation are off in Case 2, and ``load_case2`` asserts that they are.
"""

from __future__ import annotations

import math

import numpy as np

# solve_ivp tolerances of the SciPy baseline. Per-state absolute tolerances in
# the states' own units: [x1 (m), x2 (m/s), p1 (Pa), p2 (Pa)].
SCIPY_METHOD = "RK45"
SCIPY_RTOL = 1e-10
SCIPY_ATOL = (1e-13, 1e-11, 1e-4, 1e-4)

CAVITATION_PRESSURE_PA = -101325.0  # kCavitationPressurePa of asymmetric_cylinder.hpp


def load_case2(controller: str = "C1") -> dict:
    """Case 2's scenario as a plain dict, with the options this file leaves out asserted off.

    The run length is the baselines' argument; the scenario's duration_s is not used.
    """
    import ehservo  # only to read the scenario

    d = ehservo.load_case(2).to_dict()
    p = d["plant"]
    assert not p["valve"]["spool_dynamics"], "baseline implements no spool dynamics"
    assert not p["valve"]["dead_zone"], "baseline implements no dead zone"
    assert not p["valve"]["saturation"], "baseline implements no valve saturation"
    assert not p["friction"]["enabled"], "baseline implements no rig friction"
    assert not p["end_stops"]["enabled"], "baseline implements no end stops"
    assert not p["position_noise"]["enabled"], "baseline implements no position noise"
    assert d["simulation"]["input_delay_periods"] == 0, "baseline implements no input delay"
    assert d["trajectory"]["kind"] == "ramped_sine", "baseline implements the ramped sine only"
    c = d["controllers"][controller]
    assert c["type"] == "ppnarc", "baseline implements PPNARC only"
    assert c["error_transformation"] == "linear", "baseline implements the linear transformation only"
    return d


# ---------------------------------------------------------------- plant ----

class Plant:
    """ṡ = f(s, u, t) of asymmetric_cylinder.hpp for s = [x, v, p1, p2] (spool off)."""

    def __init__(self, d: dict):
        p = d["plant"]
        un = p["unmodelled"]
        self.A1, self.A2 = p["area_a1_m2"], p["area_a2_m2"]
        self.m, self.be = p["mass_kg"], p["bulk_modulus_pa"]
        self.Ci = p["internal_leakage_m3_per_s_pa"]
        self.b = p["viscous_friction_n_s_per_m"]
        self.kq = p["valve_gain_kq"]
        self.ps, self.pr = p["supply_pressure_pa"], p["return_pressure_pa"]
        self.V01, self.V02 = p["volume_v01_m3"], p["volume_v02_m3"]
        self.k_spring = un["load_spring_n_per_m"]
        self.k_cubic = un["load_spring_cubic_n_per_m3"]
        self.c_drag = un["quadratic_drag_n_s2_per_m2"]
        self.Ce1 = un["external_leakage_1_m3_per_s_pa"]
        self.Ce2 = un["external_leakage_2_m3_per_s_pa"]
        dist = d["disturbances"]
        self.d1 = (dist["d1_m_s2"]["amplitude"], dist["d1_m_s2"]["frequency_rad_s"], dist["d1_m_s2"]["phase_rad"])
        self.d2 = (dist["d2_m_s3"]["amplitude"], dist["d2_m_s3"]["frequency_rad_s"], dist["d2_m_s3"]["phase_rad"])

    @staticmethod
    def _ssqrt(dp: float) -> float:  # sign(Δp)·√|Δp|
        return math.sqrt(dp) if dp >= 0 else -math.sqrt(-dp)

    def derivative(self, x: float, v: float, p1: float, p2: float, u: float, t: float):
        A1, A2, m, be, kq = self.A1, self.A2, self.m, self.be, self.kq
        xv = u  # no saturation, no spool, no dead zone in Case 2
        if xv >= 0:
            q1 = kq * xv * self._ssqrt(self.ps - p1)
            q2 = kq * xv * self._ssqrt(p2 - self.pr)
        else:
            q1 = kq * xv * self._ssqrt(p1 - self.pr)
            q2 = kq * xv * self._ssqrt(self.ps - p2)
        f = self.b * v + self.k_spring * x + self.k_cubic * x * x * x + self.c_drag * v * abs(v)
        a, w, ph = self.d1
        dv = (A1 * p1 - A2 * p2 - f) / m + a * math.sin(w * t + ph)
        leak = self.Ci * (p1 - p2)
        V1 = max(self.V01 + A1 * x, 0.01 * self.V01)
        V2 = max(self.V02 - A2 * x, 0.01 * self.V02)
        dp1 = be / V1 * (-A1 * v - leak - self.Ce1 * p1 + q1)
        dp2 = be / V2 * (A2 * v + leak - self.Ce2 * p2 - q2)
        a, w, ph = self.d2
        dp1 += m * (a * math.sin(w * t + ph)) / A1
        if p1 <= CAVITATION_PRESSURE_PA and dp1 < 0:
            dp1 = 0.0
        if p2 <= CAVITATION_PRESSURE_PA and dp2 < 0:
            dp2 = 0.0
        return v, dv, dp1, dp2

    def step_rk4(self, s: np.ndarray, u: float, t: float, h: float) -> np.ndarray:
        """One classic RK4 step with u held, in step_rk4's operation order."""
        f = self.derivative
        k1 = np.array(f(*s, u, t))
        k2 = np.array(f(*(s + 0.5 * h * k1), u, t + 0.5 * h))
        k3 = np.array(f(*(s + 0.5 * h * k2), u, t + 0.5 * h))
        k4 = np.array(f(*(s + h * k3), u, t + h))
        return s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


# ----------------------------------------------------------- controller ----

def _sigmoid(a: float, b: float, c: float, s: float) -> float:
    return a / (1 + math.exp(-b * s)) + c


def _dot(w, h) -> float:
    """w·h summed in the order Eigen's fixed-size dot() sums it on x86-64 (SSE2).

    Eigen reduces pairs of lanes (packets of 2 doubles) with a recursive
    halving unroller, (p0 + (p1 + p2)) for 3 packets, adds the two lanes, then
    adds the odd element left over. Summing left to right instead changes
    Ŵᵀh(X) by an ulp from the 3rd sample on and the error trace by ~5e-18 m;
    in this order the RK4 baseline is bit-identical to ehservo.
    """

    def packets(start: int, count: int):
        if count == 1:
            return w[start] * h[start], w[start + 1] * h[start + 1]
        half = count // 2
        a, b = packets(start, half), packets(start + 2 * half, count - half)
        return a[0] + b[0], a[1] + b[1]

    n = len(w)
    if n < 2:
        return w[0] * h[0] if n else 0.0
    lanes = packets(0, n // 2)
    acc = lanes[0] + lanes[1]
    for i in range(2 * (n // 2), n):
        acc += w[i] * h[i]
    return acc


class Ppnarc:
    """PPNARC of ppnarc.hpp with the pieces it uses from the other headers."""

    def __init__(self, d: dict, controller: str = "C1"):
        c = d["controllers"][controller]
        cm = d["controller_model"]
        self.h = d["simulation"]["controller_period_s"]
        # cylinder_model.hpp
        self.m, self.A1, self.A2 = cm["mass_kg"], cm["area_a1_m2"], cm["area_a2_m2"]
        self.V01, self.V02 = cm["volume_v01_m3"], cm["volume_v02_m3"]
        self.ps, self.pr, self.dp_floor = cm["supply_pressure_pa"], cm["return_pressure_pa"], cm["min_pressure_drop_pa"]
        # performance_function.hpp
        pf = c["performance"]
        self.rho0, self.rho_inf, self.rate_k, self.T = pf["rho0_m"], pf["rho_inf_m"], pf["rate_k"], pf["settling_time_s"]
        self.k1, self.k2, self.k3 = c["k1"], c["k2"], c["k3"]
        r = c["robust"]
        self.delta1, self.delta2 = r["delta1"], r["delta2"]
        self.sigma1, self.sigma2 = r["sigma1_m2_s3"], r["sigma2_m2_s5"]
        self.w1_bar, self.w2_bar = r["w1_error_bound"], r["w2_error_bound"]
        # first_order_filter.hpp: exact zero-order-hold decay
        self.eta2, self.eta3 = c["eta2_s"], c["eta3_s"]
        self.decay2 = math.exp(-self.h / self.eta2)
        self.decay3 = math.exp(-self.h / self.eta3)
        # discontinuous_projection.hpp / AdaptiveEstimates
        self.theta_min = [float(v) for v in d["parameter_box"]["theta_min"]]
        self.theta_max = [float(v) for v in d["parameter_box"]["theta_max"]]
        self.rate_theta = [float(v) for v in c["rate_theta"]]
        th0 = [float(v) for v in c["initial_theta"]]
        if c["project_initial_theta"]:
            th0 = [min(max(v, lo), hi) for v, lo, hi in zip(th0, self.theta_min, self.theta_max)]
        self.adaptation, self.networks = bool(c["adaptation"]), bool(c["networks"])
        # slnn.hpp
        n = c["network"]
        act = n["activation"]
        self.act = (act["gain_a"], act["slope_b"], act["offset_c"])
        bound = [float(v) for v in n["input_bound"]]
        self.scale = [1.0 / v for v in bound]  # cwiseInverse
        self.rate_w1 = [float(v) * self.scale[5] for v in n["rate_w1"]]
        self.rate_w2 = [float(v) * self.scale[6] for v in n["rate_w2"]]
        self.lim1, self.lim2 = n["weight_limit_w1"], n["weight_limit_w2"]
        w1 = [min(max(float(v), -self.lim1), self.lim1) for v in n["initial_w1"]]
        w2 = [min(max(float(v), -self.lim2), self.lim2) for v in n["initial_w2"]]
        # states
        self.theta = list(th0)
        self.w1, self.w2 = w1, w2
        self.f1 = self.f2 = 0.0
        self.started = False

    def _hidden(self, X):
        a, b, c = self.act
        return [_sigmoid(a, b, c, self.scale[j] * X[j]) for j in range(len(X))]

    def update(self, t: float, rx: float, rv: float, ra: float, x1: float, x2: float, p1: float, p2: float) -> float:
        # eq. (8)
        if t >= self.T:
            rho, rho_dot = self.rho_inf, 0.0
        else:
            s = self.T - t
            decay = math.exp(-self.rate_k * t / s)
            span = self.rho0 - self.rho_inf
            rho, rho_dot = span * decay + self.rho_inf, -span * decay * self.rate_k * self.T / (s * s)
        e = x1 - rx
        z1 = e / rho  # (10), linear
        alpha1 = rv + e * rho_dot / rho - self.k1 * rho * z1  # (23)
        if not self.started:
            self.f1 = alpha1
        alpha1f_dot = (alpha1 - self.f1) / self.eta2  # (25)
        z2 = x2 - self.f1  # (26)

        X1 = [1.0, rx, rv, ra, z1, z2]
        h1 = self._hidden(X1)
        th = self.theta
        th_err = [max(v - lo, hi - v) for v, lo, hi in zip(th, self.theta_min, self.theta_max)]
        nn = self.networks
        nn1 = _dot(self.w1, h1) if nn else 0.0
        ne1 = self.w1_bar * math.sqrt(_dot(h1, h1)) if nn else 0.0
        bnd = th_err[0] * abs(x2) + ne1 + self.delta1
        ks2 = bnd * bnd / (4 * self.sigma1)  # (37)
        alpha2 = th[0] * x2 - nn1 + alpha1f_dot - (self.k2 + ks2) * z2  # (29)
        if not self.started:
            self.f2 = alpha2
        alpha2f_dot = (alpha2 - self.f2) / self.eta3  # (30)

        # hydraulic_terms of cylinder_model.hpp
        A1, A2 = self.A1, self.A2
        x3 = (A1 * p1 - A2 * p2) / self.m
        l1 = A1 / max(self.V01 + A1 * x1, 0.01 * self.V01)
        l2 = A2 / max(self.V02 - A2 * x1, 0.01 * self.V02)
        vgain = l1 * A1 + l2 * A2
        leak = (l1 + l2) * (p1 - p2)
        fl = self.dp_floor
        g1p, g2p = math.sqrt(max(self.ps - p1, fl)), math.sqrt(max(p2 - self.pr, fl))
        g1n, g2n = math.sqrt(max(p1 - self.pr, fl)), math.sqrt(max(self.ps - p2, fl))

        z3 = x3 - self.f2  # (31)
        X2 = X1 + [z3]
        h2 = self._hidden(X2)
        nn2 = _dot(self.w2, h2) if nn else 0.0
        ne2 = self.w2_bar * math.sqrt(_dot(h2, h2)) if nn else 0.0

        # pressure_loop_control of adaptive_robust_law.hpp: (38), (43)
        numerator = th[1] * vgain * x2 + th[2] * leak + alpha2f_dot - nn2
        g_ua = numerator / th[3]
        phi_x = (-vgain * x2, -leak, g_ua)
        bnd = _dot(th_err[1:], [abs(v) for v in phi_x]) + ne2 + self.delta2
        phi3 = bnd * bnd
        ks3_g = phi3 / (4 * self.theta_min[3] * self.sigma2)
        g_u = g_ua - self.k3 * z3 - ks3_g * z3
        G = l1 * g1p + l2 * g2p if g_u >= 0 else l1 * g1n + l2 * g2n
        u_a = g_ua / G
        u_s = -(self.k3 + ks3_g) * z3 / G
        u = u_a + u_s

        # adapt: (14) with the discontinuous projection, (20)-(21) by Euler
        h = self.h
        if self.adaptation:
            tau = (-x2 * z2, phi_x[0] * z3, phi_x[1] * z3, phi_x[2] * z3)  # (44)
            new = []
            for i in range(4):
                r = self.rate_theta[i] * tau[i]
                x, lo, hi = th[i], self.theta_min[i], self.theta_max[i]
                if (x >= hi and r > 0) or (x <= lo and r < 0):
                    r = 0.0
                nxt = x + h * r
                if x < lo:
                    new.append(min(nxt, hi))
                elif x > hi:
                    new.append(max(nxt, lo))
                else:
                    new.append(min(max(nxt, lo), hi))
            self.theta = new
        if nn:
            self.w1 = [min(max(w + h * (rw * hj * z2), -self.lim1), self.lim1)
                       for w, rw, hj in zip(self.w1, self.rate_w1, h1)]
            self.w2 = [min(max(w + h * (rw * hj * z3), -self.lim2), self.lim2)
                       for w, rw, hj in zip(self.w2, self.rate_w2, h2)]
        # filters, exact ZOH
        self.f1 = alpha1 + (self.f1 - alpha1) * self.decay2
        self.f2 = alpha2 + (self.f2 - alpha2) * self.decay3
        self.started = True
        return u


class Reference:
    """Ramped sine of reference_trajectory.hpp: x1d = A·sin(ωt)·(1 − e^(−t/τ)) + offset."""

    def __init__(self, d: dict):
        tr = d["trajectory"]
        self.A, self.w, self.tau, self.off = tr["amplitude_m"], tr["frequency_rad_s"], tr["ramp_time_constant_s"], tr["offset_m"]

    def __call__(self, t: float):
        A, w, tau = self.A, self.w, self.tau
        s, c = math.sin(w * t), math.cos(w * t)
        E = math.exp(-t / tau)
        g, g1, g2 = 1 - E, E / tau, -E / (tau * tau)
        x = A * s * g + self.off
        v = A * (w * c * g + s * g1)
        a = A * (-w * w * s * g + 2 * w * c * g1 + s * g2)
        return x, v, a


# ---------------------------------------------------------------- loops ----

def _setup(duration_s: float):
    d = load_case2()
    sim = d["simulation"]
    h = sim["controller_period_s"]
    n = int(round(duration_s / h))  # SimulationParams::samples(): llround
    ini = d["initial_state"]
    s0 = np.array([ini["position_m"], ini["velocity_m_s"], ini["p1_pa"], ini["p2_pa"]], dtype=float)
    return d, h, n, int(sim["plant_substeps"]), s0, Plant(d), Ppnarc(d), Reference(d)


def run_numpy_rk4(duration_s: float):
    """Case 2 / C1 with a plain fixed-step RK4 loop: ``plant_substeps`` steps per period, u held."""
    d, h, n, substeps, s, plant, ctrl, ref = _setup(duration_s)
    t_out, e_out = np.empty(n), np.empty(n)
    hs = h / substeps
    for k in range(n):
        t = k * h  # by multiplication, as simulator.hpp
        rx, rv, ra = ref(t)
        u = ctrl.update(t, rx, rv, ra, s[0], s[1], s[2], s[3])
        t_out[k], e_out[k] = t, s[0] - rx
        if not (math.isfinite(u) and np.all(np.isfinite(s))):
            return t_out[: k + 1], e_out[: k + 1]
        for i in range(substeps):
            s = plant.step_rk4(s, u, t + i * hs, hs)
    return t_out, e_out


def run_scipy(duration_s: float, rtol: float = SCIPY_RTOL, atol=SCIPY_ATOL, method: str = SCIPY_METHOD):
    """Case 2 / C1 with ``scipy.integrate.solve_ivp`` over each controller period, u held."""
    from scipy.integrate import solve_ivp

    d, h, n, _, s, plant, ctrl, ref = _setup(duration_s)
    t_out, e_out = np.empty(n), np.empty(n)
    atol = np.asarray(atol, dtype=float)

    def rhs(t, y, u):
        return plant.derivative(y[0], y[1], y[2], y[3], u, t)

    for k in range(n):
        t = k * h
        rx, rv, ra = ref(t)
        u = ctrl.update(t, rx, rv, ra, s[0], s[1], s[2], s[3])
        t_out[k], e_out[k] = t, s[0] - rx
        if not (math.isfinite(u) and np.all(np.isfinite(s))):
            return t_out[: k + 1], e_out[: k + 1]
        sol = solve_ivp(rhs, (t, (k + 1) * h), s, method=method, rtol=rtol, atol=atol, args=(u,))
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at t = {t}: {sol.message}")
        s = sol.y[:, -1]
    return t_out, e_out


if __name__ == "__main__":  # informational wall times of 1 s of Case 2
    import time

    import ehservo

    cfg = ehservo.load_case(2, {"simulation.duration_s": 1.0, "metrics.window_s": 1.0})
    t0 = time.perf_counter()
    e_ref = ehservo.simulate(cfg, "C1").trace[:, 10]
    print(f"ehservo      {time.perf_counter() - t0:8.3f} s")
    for name, fn in (("numpy_rk4", run_numpy_rk4), ("scipy", run_scipy)):
        t0 = time.perf_counter()
        _, e = fn(1.0)
        dt = time.perf_counter() - t0
        print(f"{name:12s} {dt:8.3f} s   max|e - e_ehservo| = {np.max(np.abs(e - e_ref)):.3e} m")
