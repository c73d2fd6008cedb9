"""The bench/ baselines run the same Case 2 loop as ehservo, so the speed
comparison is of equal work: the same error trace to a stated tolerance.

Measured (x86-64, glibc, SciPy 1.17, 1 s of Case 2, 10,000 samples, max|e| ≈ 1.8e-5 m):
* NumPy fixed-step RK4: max |Δe| = 1.6e-17 m. The same IEEE operations in the
  same order and the same libm, except that the baseline calls sin, cos and
  exp at every instant where ehservo turns a phasor along the run's grid
  (within the rounding of ωt). Asserted to 1e-15 m, which another build of
  ehservo (another compiler's FMA contraction or vector width reordering a
  sum) also meets; one reordered dot product alone gave ~5e-18 m.
* SciPy solve_ivp (RK45, rtol 1e-10, per-state atol) per controller period:
  max |Δe| = 1.2e-13 m against ehservo's RK4 at one step per period. Asserted
  to 1e-12 m (about 5e-8 of max |e|): adaptive steps differ from the fixed RK4
  steps by the truncation error of either integrator.
No timing is asserted.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import ehservo

pytest.importorskip("scipy")

_PATH = Path(__file__).resolve().parents[1] / "bench" / "baselines.py"
_spec = importlib.util.spec_from_file_location("ehservo_bench_baselines", _PATH)
baselines = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(baselines)

DURATION_S = 1.0
RK4_TOL_M = 1e-15
SCIPY_TOL_M = 1e-12


@pytest.fixture(scope="module")
def reference():
    cfg = ehservo.load_case(2, {"simulation.duration_s": DURATION_S, "metrics.window_s": DURATION_S})
    result = ehservo.simulate(cfg, "C1")
    assert not result.diverged
    trace = np.asarray(result.trace)
    return trace[:, 0], trace[:, 10]  # t_s, e_m


def test_numpy_rk4_matches_ehservo(reference):
    t_ref, e_ref = reference
    t, e = baselines.run_numpy_rk4(DURATION_S)
    assert t.shape == t_ref.shape
    np.testing.assert_array_equal(t, t_ref)
    assert np.max(np.abs(e_ref)) > 1e-6  # the loop does something
    assert np.max(np.abs(e - e_ref)) <= RK4_TOL_M


def test_scipy_matches_ehservo(reference):
    t_ref, e_ref = reference
    t, e = baselines.run_scipy(DURATION_S)
    assert t.shape == t_ref.shape
    np.testing.assert_array_equal(t, t_ref)
    assert np.max(np.abs(e - e_ref)) <= SCIPY_TOL_M
