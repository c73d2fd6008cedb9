// Excitation plans (firmware_config/rig/excitation.toml): the commissioning
// run of a rig, its steps and the safety envelope the node enforces in every
// tick, loaded and checked against the rig before anything moves; and the
// node that runs one (ehservo-rt --excite). Setup only; toml_reader.hpp has
// the rules every configuration file follows.
//
// Refused at load, beyond each value's own range:
//   - a band above a fifth of the loop's rate (five samples a cycle: the
//     CANopen loop's period of delay and the valve's hold already cost
//     108° there), or one whose lowest line does not fit twice into the
//     signal's full-amplitude part;
//   - an amplitude that cannot fit the window: open loop, the velocity cap
//     times the longest the signal keeps one sign must fit in half the
//     window; closed loop, the hold's proportional band (amplitude / kp)
//     must fit in half the distance from the centre to the nearer edge (the
//     hydraulic resonance amplifies it), and amplitude + the hold's output
//     limit within the command limit;
//   - direction-check pulses that could leave half the window at the
//     velocity cap, or that could not reach their minimum travel below it.
#pragma once

#include <toml++/toml.h>

#include <algorithm>
#include <optional>
#include <string>
#include <vector>

#include "ehservo/can/controller_node.hpp"
#include "ehservo/can/safety_envelope.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo/config/toml_reader.hpp"
#include "ehservo/control/any_controller.hpp"
#include "ehservo/control/excitation_command.hpp"
#include "ehservo/plant/asymmetric_cylinder.hpp"

namespace ehservo {

inline constexpr std::int64_t kExcitationSchemaVersion = 1;
inline constexpr Scalar kExcitationBandFraction = 0.2;  // f_hi ≤ this / T

struct ExcitationConfig {
  std::string source;
  std::string name;
  std::string description;
  ExcitationPlanParams plan;
  SafetyEnvelope envelope;
  Scalar end_stop_min_m = 0, end_stop_max_m = 0, margin_m = 0;  // as written: the window is the stops less the margin
};

struct ExcitationLoadResult {
  std::optional<ExcitationConfig> config;
  std::vector<ConfigIssue> issues;
};

namespace detail {

// [envelope] as written, and the SafetyEnvelope it makes.
struct EnvelopeSection {
  ExcitationConfig& c;
  template <class V>
  void visit(V& v) {
    v("end_stop_min_m", c.end_stop_min_m);
    v("end_stop_max_m", c.end_stop_max_m);
    v("margin_m", c.margin_m);
    v("velocity_max_m_s", c.envelope.velocity_max_m_s);
    v("pressure_min_pa", c.envelope.pressure_min_pa);
    v("pressure_max_pa", c.envelope.pressure_max_pa);
    v("command_max", c.envelope.command_max);
    v("command_rate_max_per_s", c.envelope.command_rate_max_per_s);
  }
};

struct HoldSection {
  ExcitationPlanParams& p;
  template <class V>
  void visit(V& v) {
    v("centre_m", p.centre_m);
    p.hold.visit(v);
    v("move_speed_m_s", p.move.speed_m_s);
    v("move_min_time_s", p.move.min_time_s);
  }
};

inline void read_steps(const toml::table& root, const std::string& file, ExcitationPlanParams& plan,
                       std::vector<ConfigIssue>& issues) {
  const toml::node* n = root.get("steps");
  const toml::array* steps = n ? n->as_array() : nullptr;
  if (!steps || steps->empty() || !steps->is_array_of_tables()) {
    issues.push_back({file, "steps", n ? "expected an array of [[steps]] tables" + where(*n)
                                       : "missing: the plan needs [[steps]], a direction_check first"});
    return;
  }
  if (steps->size() > static_cast<std::size_t>(ExcitationPlanParams::kMaxSteps)) {
    issues.push_back({file, "steps", std::to_string(steps->size()) + " steps: a plan has at most " +
                                         std::to_string(ExcitationPlanParams::kMaxSteps) + where(*n)});
    return;
  }
  plan.step_count = static_cast<int>(steps->size());
  for (std::size_t i = 0; i < steps->size(); ++i) {
    const toml::table& t = *steps->get(i)->as_table();
    const std::string path = "steps[" + std::to_string(i) + "]";
    ExcitationStep& s = plan.steps[i];
    TomlReader r(t, path, file, issues);
    std::string kind;
    r("kind", kind);
    if (kind == "direction_check") {
      s.kind = ExcitationStepKind::kDirectionCheck;
      r("amplitude", s.check.amplitude);
      r("pulse_s", s.check.pulse_s);
      r("pause_s", s.check.pause_s);
      r("min_travel_m", s.check.min_travel_m);
    } else if (kind == "multisine" || kind == "prbs" || kind == "chirp") {
      s.signal.kind = kind == "multisine" ? ExcitationKind::kMultisine
                                          : (kind == "prbs" ? ExcitationKind::kPrbs : ExcitationKind::kChirp);
      std::string loop;
      r("loop", loop);
      if (loop == "open" || loop == "closed")
        s.kind = loop == "open" ? ExcitationStepKind::kOpenLoop : ExcitationStepKind::kClosedLoop;
      else if (t.get("loop") && t.get("loop")->is_string())
        issues.push_back({file, path + ".loop", "\"" + loop + "\" is not one of \"open\", \"closed\"" +
                                                    where(*t.get("loop"))});
      Vector2 band(s.signal.band_low_hz, s.signal.band_high_hz);
      r("band_hz", band);
      s.signal.band_low_hz = band[0];
      s.signal.band_high_hz = band[1];
      r("amplitude_extend", s.signal.amplitude_extend);
      r("amplitude_retract", s.signal.amplitude_retract);
      r("duration_s", s.signal.duration_s);
      r("fade_s", s.signal.fade_s);
      if (s.signal.kind == ExcitationKind::kMultisine) r("lines", s.signal.lines);
      if (s.signal.kind == ExcitationKind::kPrbs) r("seed", s.signal.seed);
    } else if (t.get("kind") && t.get("kind")->is_string()) {
      issues.push_back({file, path + ".kind", "\"" + kind +
                                                  "\" is not one of \"direction_check\", \"multisine\", \"prbs\", "
                                                  "\"chirp\"" + where(*t.get("kind"))});
      continue;
    }
    r.finish();
  }
}

inline void validate_excitation(Validator& v, ExcitationConfig& c, const RigConfig& rig) {
  const Scalar T = rig.can.bus.sync_period_s;
  SafetyEnvelope& e = c.envelope;
  ExcitationPlanParams& p = c.plan;
  v.less("envelope.end_stop_min_m", c.end_stop_min_m, "end_stop_max_m", c.end_stop_max_m);
  v.positive("envelope.margin_m", c.margin_m);
  e.enabled = true;
  e.position_min_m = c.end_stop_min_m + c.margin_m;
  e.position_max_m = c.end_stop_max_m - c.margin_m;
  const Scalar width = e.position_max_m - e.position_min_m;
  if (!(width > 0))
    v.fail("envelope.margin_m", format_real(c.margin_m) + " leaves no window between the end stops [" +
                                    format_real(c.end_stop_min_m) + ", " + format_real(c.end_stop_max_m) + "]");
  // The margin must hold the stopping distance at the velocity cap: the breach is seen in a sample one period
  // old and the centred command reaches the valve one period later, the spool closes within its 2 % settling
  // time 4/(ζ·ω_v), and the closed chambers then stop the mass within v/ω_h (an undamped oil spring, at the
  // window's softest point). The rig scenario's valve and cylinder are the model of the machine being excited.
  const CylinderParams& plant = rig.scenario.plant;
  Scalar softest_rad_s = plant.hydraulic_natural_frequency_rad_s(e.position_min_m);
  for (int i = 1; width > 0 && i <= 64; ++i)
    softest_rad_s = std::min(softest_rad_s, plant.hydraulic_natural_frequency_rad_s(e.position_min_m + width * i / 64));
  const Scalar spool_close_s = 4 / (plant.valve.spool_damping_ratio * plant.valve.spool_natural_frequency_rad_s);
  const Scalar stopping_m = e.velocity_max_m_s * (2 * T + spool_close_s) + e.velocity_max_m_s / softest_rad_s;
  if (e.velocity_max_m_s > 0 && c.margin_m > 0 && !(c.margin_m >= stopping_m))
    v.fail("envelope.margin_m", format_real(c.margin_m) + " m is less than the stopping distance at velocity_max_m_s = " +
                                    format_real(e.velocity_max_m_s) + " m/s: " + format_real(stopping_m) +
                                    " m (two periods, the spool's closing " + format_real(spool_close_s) +
                                    " s, the oil spring at " + format_real(softest_rad_s / (2 * kPi)) + " Hz)");
  // Inside what the sensors can report: a limit beyond a sensor's range would never show its breach.
  const PdoSignal& position = rig.can.position_sensor.position;
  if (width > 0 && !(e.position_min_m >= position.plausible_min && e.position_max_m <= position.plausible_max))
    v.fail("envelope.end_stop_max_m", "the window [" + format_real(e.position_min_m) + ", " +
                                          format_real(e.position_max_m) + "] m must lie inside the position sensor's "
                                          "plausible range [" + format_real(position.plausible_min) + ", " +
                                          format_real(position.plausible_max) + "] (the rig file)");
  for (const PdoSignal* p : {&rig.can.pressure_p1.pressure, &rig.can.pressure_p2.pressure})
    if (!(e.pressure_min_pa >= p->plausible_min && e.pressure_max_pa <= p->plausible_max)) {
      v.fail("envelope.pressure_max_pa", "[pressure_min_pa, pressure_max_pa] = [" + format_real(e.pressure_min_pa) +
                                             ", " + format_real(e.pressure_max_pa) + "] Pa must lie inside the "
                                             "transducers' plausible range [" + format_real(p->plausible_min) + ", " +
                                             format_real(p->plausible_max) + "] (the rig file)");
      break;
    }
  v.positive("envelope.velocity_max_m_s", e.velocity_max_m_s);
  v.greater("envelope.pressure_min_pa", e.pressure_min_pa, "absolute vacuum (gauge)", kCavitationPressurePa);
  v.less("envelope.pressure_min_pa", e.pressure_min_pa, "pressure_max_pa", e.pressure_max_pa);
  v.positive("envelope.command_max", e.command_max);
  if (!(e.command_max <= rig.can.valve.full_scale_command))
    v.fail("envelope.command_max", format_real(e.command_max) + " must be <= the rig's valve.full_scale_command = " +
                                       format_real(rig.can.valve.full_scale_command));
  v.positive("envelope.command_rate_max_per_s", e.command_rate_max_per_s);
  p.command_max = e.command_max;
  p.command_rate_max_per_s = e.command_rate_max_per_s;

  v.positive("hold.kp_per_m", p.hold.kp_per_m);
  v.non_negative("hold.ki_per_m_s", p.hold.ki_per_m_s);
  v.non_negative("hold.kd_s_per_m", p.hold.kd_s_per_m);
  v.non_negative("hold.kv_s_per_m", p.hold.kv_s_per_m);
  v.positive("hold.output_limit", p.hold.output_limit);
  v.positive("hold.move_speed_m_s", p.move.speed_m_s);
  v.positive("hold.move_min_time_s", p.move.min_time_s);
  p.move.max_start_error_m = 0;  // always the blend: the hold never jumps
  if (width > 0) v.within("hold.centre_m", p.centre_m, "window min", e.position_min_m, "window max", e.position_max_m);
  const Scalar to_edge = std::min(p.centre_m - e.position_min_m, e.position_max_m - p.centre_m);

  for (int i = 0; i < p.step_count; ++i) {
    const ExcitationStep& s = p.steps[i];
    const std::string k = "steps[" + std::to_string(i) + "]";
    if ((i == 0) != (s.kind == ExcitationStepKind::kDirectionCheck)) {
      v.fail(k + ".kind", i == 0 ? "the first step must be the direction_check: nothing closes a loop before the "
                                   "plant's sign is known"
                                 : "only the first step is a direction_check");
      continue;
    }
    if (s.kind == ExcitationStepKind::kDirectionCheck) {
      const DirectionCheckParams& d = s.check;
      v.positive(k + ".amplitude", d.amplitude);
      if (!(d.amplitude <= e.command_max))
        v.fail(k + ".amplitude", format_real(d.amplitude) + " must be <= envelope.command_max = " +
                                     format_real(e.command_max));
      v.at_least(k + ".pulse_s", d.pulse_s, "two periods", 2 * T);
      v.at_least(k + ".pause_s", d.pause_s, "two periods", 2 * T);
      v.positive(k + ".min_travel_m", d.min_travel_m);
      const Scalar reach = e.velocity_max_m_s * (d.pulse_s + d.pause_s);
      if (width > 0 && !(reach <= 0.5 * width))
        v.fail(k + ".pulse_s", "a pulse may move the piston " + format_real(reach) +
                                   " m at the velocity cap (pulse and pause), more than half the window " +
                                   format_real(0.5 * width) + " m");
      if (!(d.min_travel_m < e.velocity_max_m_s * d.pulse_s))
        v.fail(k + ".min_travel_m", format_real(d.min_travel_m) + " m cannot be reached in pulse_s = " +
                                        format_real(d.pulse_s) + " s below the velocity cap");
      continue;
    }
    const ExcitationSignalParams& g = s.signal;
    v.positive(k + ".band_hz[0]", g.band_low_hz);
    v.less(k + ".band_hz[0]", g.band_low_hz, "band_hz[1]", g.band_high_hz);
    if (!(g.band_high_hz <= kExcitationBandFraction / T))
      v.fail(k + ".band_hz[1]", format_real(g.band_high_hz) + " Hz exceeds what the loop's period can excite: at " +
                                    format_real(1 / T) + " Hz at most " + format_real(kExcitationBandFraction / T) +
                                    " Hz (five samples a cycle)");
    v.non_negative(k + ".fade_s", g.fade_s);
    v.greater(k + ".duration_s", g.duration_s, "2 fade_s", 2 * g.fade_s);
    const Scalar full = g.duration_s - 2 * g.fade_s;
    if (g.band_low_hz > 0 && full > 0 && !(g.band_low_hz >= 2 / full))
      v.fail(k + ".band_hz[0]", format_real(g.band_low_hz) + " Hz: two cycles need " + format_real(2 / g.band_low_hz) +
                                    " s at full amplitude, the step has " + format_real(full) +
                                    " (duration_s less two fades)");
    v.positive(k + ".amplitude_extend", g.amplitude_extend);
    v.positive(k + ".amplitude_retract", g.amplitude_retract);
    if (g.kind == ExcitationKind::kMultisine && (g.lines < 1 || g.lines > ExcitationSignal::kMaxLines))
      v.fail(k + ".lines", std::to_string(g.lines) + " must lie in [1, " + std::to_string(ExcitationSignal::kMaxLines) + "]");
    if (g.kind == ExcitationKind::kPrbs && g.seed == 0) v.fail(k + ".seed", "must be >= 1 (the register's start state)");
    if (!(g.band_low_hz > 0 && g.band_low_hz < g.band_high_hz && g.band_high_hz <= kExcitationBandFraction / T))
      continue;  // the band is wrong: nothing below can be judged
    const ExcitationSignal signal(g, T);
    if (g.kind == ExcitationKind::kPrbs && ((std::uint64_t{1} << signal.prbs_bits()) - 1) * signal.prbs_clock_periods() * T <
                                               1 / g.band_low_hz)
      v.fail(k + ".band_hz", "a PRBS of at most " + std::to_string(ExcitationSignal::kMaxPrbsBits) +
                                 " bits cannot span the band at this period");
    const Scalar amplitude = std::max(g.amplitude_extend, g.amplitude_retract);
    if (s.kind == ExcitationStepKind::kOpenLoop) {
      if (!(amplitude <= e.command_max))
        v.fail(k + ".amplitude_extend", format_real(amplitude) + " must be <= envelope.command_max = " +
                                            format_real(e.command_max));
      const Scalar reach = e.velocity_max_m_s * signal.longest_same_sign_s();
      if (width > 0 && !(reach <= 0.5 * width))
        v.fail(k + ".amplitude_extend", "open loop, the piston may move " + format_real(reach) +
                                            " m one way (the velocity cap for " +
                                            format_real(signal.longest_same_sign_s()) +
                                            " s of one sign), more than half the window " + format_real(0.5 * width) +
                                            " m: close the loop, or raise band_hz[0]");
    } else {
      if (!(amplitude + p.hold.output_limit <= e.command_max))
        v.fail(k + ".amplitude_extend", format_real(amplitude) + " + hold.output_limit = " +
                                            format_real(amplitude + p.hold.output_limit) +
                                            " must be <= envelope.command_max = " + format_real(e.command_max));
      const Scalar band = amplitude / p.hold.kp_per_m;
      if (width > 0 && p.hold.kp_per_m > 0 && !(band <= 0.5 * to_edge))
        v.fail(k + ".amplitude_extend", "the hold's proportional band amplitude / kp = " + format_real(band) +
                                            " m exceeds half the distance from hold.centre_m to the window's edge (" +
                                            format_real(0.5 * to_edge) + " m)");
    }
  }
}

}  // namespace detail

// Parses an excitation plan from TOML text (`path` names it in messages)
// and checks it against the rig it runs on; `overrides` replace values first.
inline ExcitationLoadResult load_excitation_text(const std::string& text, const std::string& path,
                                                 const RigConfig& rig, const ConfigOverrides& overrides = {}) {
  ExcitationLoadResult out;
  std::optional<toml::table> root = parse_config_text(text, path, out.issues);
  if (!root) return out;
  apply_overrides(*root, overrides, path, out.issues);
  if (!out.issues.empty()) return out;
  ExcitationConfig c;
  c.source = path;
  TomlReader r(*root, "", path, out.issues);
  check_schema_version(*root, r, kExcitationSchemaVersion);
  r("name", c.name);
  r("description", c.description);
  detail::EnvelopeSection envelope{c};
  r.section("envelope", envelope);
  detail::HoldSection hold{c.plan};
  r.section("hold", hold);
  detail::read_steps(*root, path, c.plan, out.issues);
  r.finish({"schema_version", "steps"});
  const std::size_t read_issues = out.issues.size();
  Validator v(path, out.issues);
  detail::validate_excitation(v, c, rig);
  detail::add_lines(*root, path, {}, out.issues, read_issues);
  mark_overridden(out.issues, overrides);
  if (out.issues.empty()) out.config = std::move(c);
  return out;
}

// Reads the file and loads it as load_excitation_text does.
inline ExcitationLoadResult load_excitation_file(const std::string& path, const RigConfig& rig,
                                                 const ConfigOverrides& overrides = {}) {
  ExcitationLoadResult out;
  std::optional<std::string> text = read_config_text(path, out.issues);
  return text ? load_excitation_text(*text, path, rig, overrides) : out;
}

// The node of an excitation run: the rig's network, the plan as its
// controller and its envelope enforced. The plan follows no trajectory, so
// the rig's position-following band gives way to the envelope's window, the
// limit the plan is held to; the node's reference stays at the hold's centre.
inline ControllerNode<AnyController> make_excitation_node(const RigConfig& rig, const ExcitationConfig& excitation) {
  CanMap map = rig.can;
  map.supervision.position_following_band_m =
      std::max(map.supervision.position_following_band_m,
               excitation.envelope.position_max_m - excitation.envelope.position_min_m);
  TrajectoryParams centre;
  centre.amplitude_m = 0;
  centre.offset_m = excitation.plan.centre_m;
  return ControllerNode<AnyController>(map, centre, ExcitationCommand(excitation.plan, map.bus.sync_period_s),
                                       excitation.envelope);
}

}  // namespace ehservo
