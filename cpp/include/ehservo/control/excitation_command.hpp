// An excitation plan run as a controller: the commissioning run that logs
// what the identification of θ needs (ehservo-rt --excite). Its steps, in
// order from the first running tick:
//   direction check (open loop, where the piston stands): a pause (u = 0:
//     the drift of the valve's null, leakage and load, measured), a pulse +a,
//     a pause, a pulse −a, a pause; each pulse must move the piston by at
//     least min_travel_m in its sign beyond that drift by the end of the
//     pause after it, as model (2) and the rig file's scales have it (a
//     positive opening extends, x grows), and the measured velocity must
//     say so too (its integral over the pulse at least half the travel, in
//     its sign: an inverted velocity scale turns the hold's kd into positive
//     feedback). Anything else is
//     reported in diagnostics().check_failure, which the node latches
//     (direction_check): a closed loop on an inverted sign runs away;
//   open loop: the injected signal alone;
//   closed loop: a PID (pid.hpp) holding `centre_m` plus the injected
//     signal, the hold moving there along TrajectoryApproach's C³ blend from
//     wherever it takes over (the first closed-loop step, or one after an
//     open-loop step), its integrator reset: it never jumps.
// After the last step the hold stays if it held the last step, without
// injection (finished()); after an open-loop last step u stays 0. The
// command is kept inside the envelope's amplitude and rate limits here, so
// that the node's own check of them (SafetyEnvelope) guards against this
// code, not against the plan. The node's reference is not used.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>

#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/excitation_signal.hpp"
#include "ehservo/control/pid.hpp"
#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/control/trajectory_approach.hpp"

namespace ehservo {

enum class ExcitationStepKind : std::uint8_t { kDirectionCheck, kOpenLoop, kClosedLoop };

struct DirectionCheckParams {
  Scalar amplitude = 0.5;     // u of each pulse
  Scalar pulse_s = 0.1;
  Scalar pause_s = 0.3;       // before, between and after the pulses
  Scalar min_travel_m = 2e-4;  // the least response in the pulse's sign that counts

  Scalar duration_s() const noexcept { return 3 * pause_s + 2 * pulse_s; }
};

struct ExcitationStep {
  ExcitationStepKind kind = ExcitationStepKind::kClosedLoop;
  DirectionCheckParams check;    // kDirectionCheck
  ExcitationSignalParams signal;  // kOpenLoop, kClosedLoop

  Scalar duration_s() const noexcept {
    return kind == ExcitationStepKind::kDirectionCheck ? check.duration_s() : signal.duration_s;
  }
};

struct ExcitationPlanParams {
  static constexpr int kMaxSteps = 16;
  std::array<ExcitationStep, kMaxSteps> steps{};
  int step_count = 0;
  PidGains hold;            // the closed-loop steps' PID
  Scalar centre_m = 0;      // where they hold the piston
  ApproachParams move;      // how the hold moves there
  Scalar command_max = 10;  // |u| ≤ this (the envelope's)
  Scalar command_rate_max_per_s = 1e3;  // |Δu| ≤ this·T a period (the envelope's)

  Scalar duration_s() const noexcept {
    Scalar d = 0;
    for (int i = 0; i < step_count; ++i) d += steps[i].duration_s();
    return d;
  }
};

// diagnostics().check_failure of a failed direction check.
enum DirectionCheckFailure : std::uint32_t {
  kDirectionCheckPassed = 0,
  kExtendPulseReversed = 1,  // +a moved the piston the other way: the sign is inverted
  kExtendPulseNoResponse = 2,
  kRetractPulseReversed = 3,
  kRetractPulseNoResponse = 4,
  kVelocityDisagrees = 5,  // the position answered, the velocity signal did not (its scale's sign, or none)
};

class ExcitationCommand {
 public:
  ExcitationCommand(const ExcitationPlanParams& plan, Scalar period_s) noexcept
      : plan_(plan), h_(period_s), pid_(plan.hold, period_s) {
    Scalar start = 0;
    for (int i = 0; i < plan_.step_count; ++i) {
      start_s_[i] = start;
      signal_[i] = ExcitationSignal(plan_.steps[i].signal, period_s);
      start += plan_.steps[i].duration_s();
    }
    end_s_ = start;
  }

  void reset() noexcept {
    pid_.reset();
    for (int i = 0; i < plan_.step_count; ++i) signal_[i] = ExcitationSignal(plan_.steps[i].signal, h_);
    holding_ = false;
    u_last_ = 0;
    pulse_start_x_ = pulse_start_s_ = drift_m_s_ = velocity_travel_ = 0;
    check_stage_ = 0;
    diag_ = ControllerDiagnostics{};
  }

  // One period at t (s since the run began). Real-time: no allocation, no exception.
  Scalar update(Scalar t, const Reference& /*r*/, const Measurement& y) noexcept {
    const int i = step_at(t);
    diag_.plan_step = i < plan_.step_count ? i : -1;
    diag_.e = ControllerDiagnostics::kNone;
    Scalar u = 0;
    bool held = false;
    if (diag_.check_failure == kDirectionCheckPassed) {
      if (i < plan_.step_count && plan_.steps[i].kind == ExcitationStepKind::kDirectionCheck) {
        u = direction_check(plan_.steps[i].check, t - start_s_[i], y);
      } else if (i < plan_.step_count && plan_.steps[i].kind == ExcitationStepKind::kOpenLoop) {
        u = signal_[i].value(t - start_s_[i]);
      } else if (i < plan_.step_count || holding_) {
        u = hold(t, y) + (i < plan_.step_count ? signal_[i].value(t - start_s_[i]) : 0);
        held = true;
      }
    }
    holding_ = held;
    // Inside the envelope's limits: the amplitude, then the rate from the last command.
    const Scalar limit = plan_.command_max, step = plan_.command_rate_max_per_s * h_;
    u = std::clamp(u, -limit, limit);
    u = std::clamp(u, u_last_ - step, u_last_ + step);
    u_last_ = u;
    return u;
  }

  // Every step done: the hold alone from here (or u = 0 with none).
  bool finished(Scalar t) const noexcept { return !(t < end_s_); }
  Scalar duration_s() const noexcept { return end_s_; }
  const ExcitationPlanParams& plan() const noexcept { return plan_; }
  const ControllerDiagnostics& diagnostics() const noexcept { return diag_; }
  Scalar period_s() const noexcept { return h_; }

 private:
  int step_at(Scalar t) const noexcept {
    int i = 0;
    while (i < plan_.step_count && !(t < start_s_[i] + plan_.steps[i].duration_s() - 1e-9)) ++i;
    return i;
  }

  // The pulses, each judged at the end of the pause after it against the
  // drift the first pause showed.
  Scalar direction_check(const DirectionCheckParams& c, Scalar tau, const Measurement& y) noexcept {
    const Scalar x = y.position_m;
    const Scalar plus_on = c.pause_s, plus_judged = plus_on + c.pulse_s + c.pause_s;
    const Scalar minus_on = plus_judged, minus_judged = minus_on + c.pulse_s + c.pause_s - h_;  // the last period
    if (check_stage_ == 0) {
      pulse_start_x_ = x;
      pulse_start_s_ = tau;
      check_stage_ = 1;
    }
    if (check_stage_ == 1 && tau >= plus_on - 1e-9) {
      drift_m_s_ = (x - pulse_start_x_) / (tau - pulse_start_s_);
      start_pulse(x, tau);
    }
    if (check_stage_ == 2 && tau >= plus_judged - 1e-9) {
      judge(x - pulse_start_x_ - drift(tau), velocity_travel_ - drift(tau), c.min_travel_m, kExtendPulseReversed,
            kExtendPulseNoResponse);
      start_pulse(x, tau);
    }
    if (check_stage_ == 3 && tau >= minus_judged - 1e-9) {
      judge(pulse_start_x_ - x + drift(tau), -velocity_travel_ + drift(tau), c.min_travel_m, kRetractPulseReversed,
            kRetractPulseNoResponse);
      check_stage_ = 4;
    }
    velocity_travel_ += h_ * y.velocity_m_s;  // over the pulse and its pause, from the period it began
    if (diag_.check_failure != kDirectionCheckPassed) return 0;
    if (tau >= plus_on - 1e-9 && tau < plus_on + c.pulse_s - 1e-9) return c.amplitude;
    if (tau >= minus_on - 1e-9 && tau < minus_on + c.pulse_s - 1e-9) return -c.amplitude;
    return 0;
  }

  void start_pulse(Scalar x, Scalar tau) noexcept {
    pulse_start_x_ = x;
    pulse_start_s_ = tau;
    velocity_travel_ = 0;
    ++check_stage_;
  }
  Scalar drift(Scalar tau) const noexcept { return drift_m_s_ * (tau - pulse_start_s_); }

  // travel: the position's, in the pulse's sign, beyond the drift; by_velocity: the same from the measured
  // velocity.
  void judge(Scalar travel, Scalar by_velocity, Scalar min_travel, std::uint32_t reversed, std::uint32_t none) noexcept {
    if (travel >= min_travel) {
      if (!(by_velocity >= 0.5 * travel)) diag_.check_failure = kVelocityDisagrees;
      return;
    }
    diag_.check_failure = travel <= -min_travel ? reversed : none;
  }

  // The PID about the centre, moving there from where it took over (it did
  // not hold in the last period).
  Scalar hold(Scalar t, const Measurement& y) noexcept {
    if (!holding_) {
      hold_start_s_ = t;
      move_.start(y.position_m - plan_.centre_m, plan_.move);
      pid_.reset();
    }
    Reference centre;
    centre.x = plan_.centre_m;
    const Reference target = move_.apply(centre, t - hold_start_s_);
    const Scalar u = pid_.update(t, target, y);
    diag_.e = y.position_m - target.x;
    return u;
  }

  ExcitationPlanParams plan_;
  Scalar h_;
  Pid pid_;
  std::array<ExcitationSignal, ExcitationPlanParams::kMaxSteps> signal_{};
  std::array<Scalar, ExcitationPlanParams::kMaxSteps> start_s_{};
  Scalar end_s_ = 0;
  TrajectoryApproach move_;
  bool holding_ = false;  // the hold ran in the last period
  Scalar hold_start_s_ = 0;
  Scalar u_last_ = 0;
  Scalar pulse_start_x_ = 0, pulse_start_s_ = 0;
  Scalar drift_m_s_ = 0;  // the first pause's: what the piston does at u = 0
  Scalar velocity_travel_ = 0;  // ∫ measured velocity dt since the pulse began
  int check_stage_ = 0;
  ControllerDiagnostics diag_;
};

}  // namespace ehservo
