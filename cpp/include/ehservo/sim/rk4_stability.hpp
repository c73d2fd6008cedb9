// Whether the simulator's classic RK4 plant step is stable for the plant's fastest modes. One RK4 step of
// ẏ = λy multiplies y by R(hλ), R(z) = 1 + z + z²/2 + z³/6 + z⁴/24; outside |R| ≤ 1 the integrator itself
// diverges, whatever the controller does, and a run would report a controller "diverging" that is not.
// The modes are the plant's linearised about rest: the spool's second-order lag, the mass on the oil
// columns at the stiffest point of the stroke the scenario uses (its damping from the viscous friction
// alone: a lighter damping is the harder case for RK4 near the imaginary axis), the slope of the smoothed
// rig friction at zero velocity, and the end stops in contact.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <complex>

#include "ehservo/plant/cylinder_params.hpp"

namespace ehservo {

// |R(z)| of one classic RK4 step on ẏ = λy, z = hλ, by Horner's rule on the real and imaginary parts
// (a complex product by operator* calls libgcc's __muldc3, a dependency the binary need not have).
inline Scalar rk4_amplification(std::complex<Scalar> z) noexcept {
  const Scalar x = z.real(), y = z.imag();
  Scalar re = Scalar(1) / 24, im = 0;
  for (const Scalar c : {Scalar(1) / 6, Scalar(0.5), Scalar(1), Scalar(1)}) {
    const Scalar r = re * x - im * y + c;
    im = re * y + im * x;
    re = r;
  }
  return std::sqrt(re * re + im * im);  // not std::hypot: glibc 2.35's new hypot symbol would raise libc6's minimum
}

// A mode of the plant: its name, its eigenvalue (upper half-plane), its natural frequency and damping.
struct PlantMode {
  const char* name = "";
  std::complex<Scalar> eigenvalue;
  Scalar natural_frequency_rad_s = 0;
  Scalar damping_ratio = 0;
};

// ω_n and ζ of s² + 2ζω_n·s + ω_n²: the eigenvalue of the faster root when overdamped.
inline PlantMode second_order_mode(const char* name, Scalar wn, Scalar zeta) noexcept {
  const std::complex<Scalar> root = zeta < 1 ? std::complex<Scalar>(-zeta * wn, wn * std::sqrt(1 - zeta * zeta))
                                             : std::complex<Scalar>(-wn * (zeta + std::sqrt(zeta * zeta - 1)), 0);
  return PlantMode{name, root, wn, zeta};
}

struct PlantModes {
  std::array<PlantMode, 4> mode{};
  int count = 0;
  void add(const PlantMode& m) noexcept { mode[static_cast<std::size_t>(count++)] = m; }
};

// The fastest modes of plant `p` with the piston in [x_lo, x_hi] (the oil spring is stiffest at an end).
inline PlantModes fastest_modes(const CylinderParams& p, Scalar x_lo, Scalar x_hi) noexcept {
  PlantModes out;
  if (p.valve.spool_dynamics)
    out.add(second_order_mode("the spool", p.valve.spool_natural_frequency_rad_s, p.valve.spool_damping_ratio));
  const Scalar wh = std::max(p.hydraulic_natural_frequency_rad_s(x_lo), p.hydraulic_natural_frequency_rad_s(x_hi));
  out.add(second_order_mode("the oil spring", wh, p.viscous_friction_n_s_per_m / (2 * p.mass_kg * wh)));
  if (p.friction.enabled) {
    // d/dv of (Fc + (Fs − Fc)·e^(−(v/vs)²))·tanh(v/v_smooth) at v = 0 is Fs/v_smooth: a damper that stiff.
    const Scalar rate = (p.viscous_friction_n_s_per_m + p.friction.breakaway_n / p.friction.smoothing_velocity_m_per_s) /
                        p.mass_kg;
    out.add(PlantMode{"the rig friction at rest", {-rate, 0}, rate, 1});
  }
  if (p.end_stops.enabled) {
    const Scalar wn = std::sqrt(p.end_stops.stiffness_n_per_m / p.mass_kg);
    out.add(second_order_mode("an end stop in contact", wn, p.end_stops.damping_n_s_per_m / (2 * p.mass_kg * wn)));
  }
  return out;
}

// The first mode RK4 at step h does not keep bounded (|R(hλ)| > 1), or nullptr.
inline const PlantMode* unstable_mode(const PlantModes& modes, Scalar h) noexcept {
  for (int i = 0; i < modes.count; ++i)
    if (rk4_amplification(h * modes.mode[static_cast<std::size_t>(i)].eigenvalue) > 1)
      return &modes.mode[static_cast<std::size_t>(i)];
  return nullptr;
}

// The fewest RK4 steps per `period` that are stable for every mode (max_substeps + 1 if none up to it is).
inline int stable_substeps(const PlantModes& modes, Scalar period, int max_substeps) noexcept {
  for (int n = 1; n <= max_substeps; ++n)
    if (unstable_mode(modes, period / n) == nullptr) return n;
  return max_substeps + 1;
}

}  // namespace ehservo
