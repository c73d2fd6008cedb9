// Scenario files (firmware_config/cases/*.toml): loading and validation
// into a CaseConfig (sim/scenario.hpp). Setup only; see toml_reader.hpp for
// the rules every configuration file follows.
//
// Controllers live under [controllers.<KEY>] with `type` and `label`; a
// table with `base = "C1"` starts as a copy of C1's table and overrides what
// it sets, which is how the paper's "other parameters the same as C1" is
// written once.
#pragma once

#include <toml++/toml.h>

#include <algorithm>
#include <cmath>
#include <optional>
#include <string>
#include <utility>
#include <variant>
#include <vector>

#include "ehservo/config/toml_reader.hpp"
#include "ehservo/control/arc_eso_nn.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/pid.hpp"
#include "ehservo/control/ppnarc.hpp"
#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/plant/cylinder_params.hpp"
#include "ehservo/sim/rk4_stability.hpp"
#include "ehservo/sim/scenario.hpp"
#include "ehservo/sim/simulator.hpp"

namespace ehservo {

struct LoadResult {
  std::optional<CaseConfig> config;  // set only when issues is empty
  std::vector<ConfigIssue> issues;
};

namespace detail {

// Mass, areas, dead volumes and pressures: the plant's and the controller's
// model have the same keys.
template <class P>
void validate_geometry(Validator& v, const std::string& k, const P& p) {
  v.positive(k + ".mass_kg", p.mass_kg);
  v.positive(k + ".area_a1_m2", p.area_a1_m2);
  v.positive(k + ".area_a2_m2", p.area_a2_m2);
  v.positive(k + ".volume_v01_m3", p.volume_v01_m3);
  v.positive(k + ".volume_v02_m3", p.volume_v02_m3);
  v.non_negative(k + ".return_pressure_pa", p.return_pressure_pa);
  v.greater(k + ".supply_pressure_pa", p.supply_pressure_pa, "return_pressure_pa", p.return_pressure_pa);
}

inline void validate_plant(Validator& v, const CylinderParams& p) {
  validate_geometry(v, "plant", p);
  v.positive("plant.bulk_modulus_pa", p.bulk_modulus_pa);
  v.non_negative("plant.internal_leakage_m3_per_s_pa", p.internal_leakage_m3_per_s_pa);
  v.non_negative("plant.viscous_friction_n_s_per_m", p.viscous_friction_n_s_per_m);
  v.positive("plant.valve_gain_kq", p.valve_gain_kq);
  v.non_negative("plant.unmodelled.external_leakage_1_m3_per_s_pa", p.unmodelled.external_leakage_1_m3_per_s_pa);
  v.non_negative("plant.unmodelled.external_leakage_2_m3_per_s_pa", p.unmodelled.external_leakage_2_m3_per_s_pa);
  v.non_negative("plant.unmodelled.quadratic_drag_n_s2_per_m2", p.unmodelled.quadratic_drag_n_s2_per_m2);
  v.positive("plant.valve.spool_natural_frequency_rad_s", p.valve.spool_natural_frequency_rad_s);
  v.positive("plant.valve.spool_damping_ratio", p.valve.spool_damping_ratio);
  v.non_negative("plant.valve.dead_zone_v", p.valve.dead_zone_v);
  v.positive("plant.valve.saturation_v", p.valve.saturation_v);
  v.non_negative("plant.friction.coulomb_n", p.friction.coulomb_n);
  v.at_least("plant.friction.breakaway_n", p.friction.breakaway_n, "coulomb_n", p.friction.coulomb_n);
  v.positive("plant.friction.stribeck_velocity_m_per_s", p.friction.stribeck_velocity_m_per_s);
  v.positive("plant.friction.smoothing_velocity_m_per_s", p.friction.smoothing_velocity_m_per_s);
  v.less("plant.end_stops.min_position_m", p.end_stops.min_position_m, "max_position_m", p.end_stops.max_position_m);
  v.positive("plant.end_stops.stiffness_n_per_m", p.end_stops.stiffness_n_per_m);
  v.non_negative("plant.end_stops.damping_n_s_per_m", p.end_stops.damping_n_s_per_m);
  v.non_negative("plant.position_noise.power_m2_s", p.position_noise.power_m2_s);
  // A noise slot is drawn per sample time: far below the controller period it
  // is work without effect, and t/sample_time must stay a sane integer.
  v.at_least("plant.position_noise.sample_time_s", p.position_noise.sample_time_s, "1e-7 s", 1e-7);
}

inline void validate_arc(Validator& v, const std::string& k, const AdaptiveRobustGains& g) {
  v.non_negative(k + ".k1", g.k1);
  v.non_negative(k + ".k2", g.k2);
  v.non_negative(k + ".k3", g.k3);
  v.non_negative(k + ".rate_theta", g.rate_theta);
  v.positive(k + ".initial_theta[3]", g.initial_theta[3]);  // θ̂4 divides u_a
  v.non_negative(k + ".robust.delta1", g.robust.delta1);
  v.non_negative(k + ".robust.delta2", g.robust.delta2);
  v.positive(k + ".robust.sigma1_m2_s3", g.robust.sigma1_m2_s3);
  v.positive(k + ".robust.sigma2_m2_s5", g.robust.sigma2_m2_s5);
  v.non_negative(k + ".robust.w1_error_bound", g.robust.w1_error_bound);
  v.non_negative(k + ".robust.w2_error_bound", g.robust.w2_error_bound);
  v.positive(k + ".network.input_bound", g.network.input_bound);
  v.non_negative(k + ".network.rate_w1", g.network.rate_w1);
  v.non_negative(k + ".network.rate_w2", g.network.rate_w2);
  v.positive(k + ".network.weight_limit_w1", g.network.weight_limit_w1);
  v.positive(k + ".network.weight_limit_w2", g.network.weight_limit_w2);
}

// The plant step must keep RK4 stable for the plant's fastest modes with the piston in [x_lo, x_hi]
// (sim/rk4_stability.hpp): outside, the integrator diverges and the run blames the controller.
inline void validate_plant_step(Validator& v, const CaseConfig& c, Scalar x_lo, Scalar x_hi) {
  const int substeps = c.simulation.plant_substeps;
  const Scalar h = c.simulation.controller_period_s / substeps;
  const PlantModes modes = fastest_modes(c.plant, x_lo, x_hi);
  const PlantMode* mode = unstable_mode(modes, h);
  if (mode == nullptr) return;
  const int needed = stable_substeps(modes, c.simulation.controller_period_s, 100000);
  v.fail("simulation.plant_substeps",
         std::to_string(substeps) + " gives a plant step of " + format_real(h) + " s, outside RK4's stability region for " +
             mode->name + " (" + format_real(mode->natural_frequency_rad_s) + " rad/s, damping " +
             format_real(mode->damping_ratio) + ": |R(hλ)| = " + format_real(rk4_amplification(h * mode->eigenvalue)) +
             " > 1): the integrator would diverge, not the controller; plant_substeps = " + std::to_string(needed) +
             " or more would do");
}

inline void validate(const CaseConfig& c, std::vector<ConfigIssue>& issues) {
  Validator v(c.source, issues);
  v.positive("simulation.duration_s", c.simulation.duration_s);
  v.positive("simulation.controller_period_s", c.simulation.controller_period_s);
  if (c.simulation.plant_substeps < 1 || c.simulation.plant_substeps > 100000)
    v.fail("simulation.plant_substeps", std::to_string(c.simulation.plant_substeps) + " must lie in [1, 100000]");
  else if (c.simulation.controller_period_s / c.simulation.plant_substeps < 1e-7)
    v.fail("simulation.plant_substeps", "a plant step of " +
                                            format_real(c.simulation.controller_period_s / c.simulation.plant_substeps) +
                                            " s is below 1e-7 s");
  if (c.simulation.input_delay_periods < 0 || c.simulation.input_delay_periods > kMaxInputDelayPeriods)
    v.fail("simulation.input_delay_periods", std::to_string(c.simulation.input_delay_periods) + " must lie in [0, " +
                                                 std::to_string(kMaxInputDelayPeriods) + "]");
  // The streaming metrics have no limit of their own; 1e9 samples keeps every count well inside int64 and is
  // more than a day at 10 kHz.
  if (c.simulation.controller_period_s > 0 && c.simulation.duration_s / c.simulation.controller_period_s > 1e9)
    v.fail("simulation.duration_s", "more than 1e9 samples of simulation.controller_period_s");
  if (c.simulation.trace_every < 1)
    v.fail("simulation.trace_every", std::to_string(c.simulation.trace_every) +
                                         " must be at least 1 (simulation.trace = false keeps no trace)");
  v.at_least("metrics.window_s", c.metrics.window_s, "simulation.controller_period_s",
             c.simulation.controller_period_s);
  v.at_least("simulation.duration_s", c.simulation.duration_s, "metrics.window_s", c.metrics.window_s);
  const std::size_t issues_before_plant = issues.size();
  validate_plant(v, c.plant);
  const bool plant_valid = issues.size() == issues_before_plant;

  const CylinderParams& p = c.plant;
  const InitialState& s0 = c.initial_state;
  v.within("initial_state.p1_pa", s0.p1_pa, "plant.return_pressure_pa", p.return_pressure_pa,
           "plant.supply_pressure_pa", p.supply_pressure_pa);
  v.within("initial_state.p2_pa", s0.p2_pa, "plant.return_pressure_pa", p.return_pressure_pa,
           "plant.supply_pressure_pa", p.supply_pressure_pa);
  // The piston must stay inside the chambers of both the plant and the
  // controller's model (V1, V2 > 0), from the start and along the trajectory.
  if (p.area_a1_m2 > 0 && p.area_a2_m2 > 0 && c.controller_model.area_a1_m2 > 0 && c.controller_model.area_a2_m2 > 0) {
    const Scalar lo = std::max(-p.volume_v01_m3 / p.area_a1_m2,
                               -c.controller_model.volume_v01_m3 / c.controller_model.area_a1_m2);
    const Scalar hi = std::min(p.volume_v02_m3 / p.area_a2_m2,
                               c.controller_model.volume_v02_m3 / c.controller_model.area_a2_m2);
    if (!(s0.position_m > lo && s0.position_m < hi))
      v.fail("initial_state.position_m", format_real(s0.position_m) + " must lie strictly inside the stroke (" +
                                             format_real(lo) + ", " + format_real(hi) + ") where V1, V2 > 0");
    const Scalar reach = std::abs(c.trajectory.amplitude_m) + std::abs(c.trajectory.offset_m);
    const Scalar x_lo = std::min(s0.position_m, c.trajectory.offset_m - std::abs(c.trajectory.amplitude_m));
    const Scalar x_hi = std::max(s0.position_m, c.trajectory.offset_m + std::abs(c.trajectory.amplitude_m));
    if (!(c.trajectory.offset_m - std::abs(c.trajectory.amplitude_m) > lo &&
          c.trajectory.offset_m + std::abs(c.trajectory.amplitude_m) < hi))
      v.fail("trajectory.amplitude_m", "offset ± amplitude reaches " + format_real(reach) +
                                           " m, outside the stroke (" + format_real(lo) + ", " + format_real(hi) +
                                           ") where V1, V2 > 0");
    else if (plant_valid && c.simulation.plant_substeps >= 1 && c.simulation.controller_period_s > 0)
      validate_plant_step(v, c, x_lo, x_hi);
  }

  v.positive("trajectory.frequency_rad_s", c.trajectory.frequency_rad_s);
  v.positive("trajectory.ramp_time_constant_s", c.trajectory.ramp_time_constant_s);

  validate_geometry(v, "controller_model", c.controller_model);
  v.positive("controller_model.min_pressure_drop_pa", c.controller_model.min_pressure_drop_pa);
  v.positive("controller_model.command_limit", c.controller_model.command_limit);

  const ParameterBox& box = c.parameter_box;
  for (int i = 0; i < 4; ++i) {
    const std::string idx = "[" + std::to_string(i) + "]";
    if (!(box.min[i] <= box.max[i]))
      v.fail("parameter_box.theta_min" + idx, format_real(box.min[i]) + " must be <= theta_max" + idx + " = " +
                                                  format_real(box.max[i]));
  }
  v.positive("parameter_box.theta_min[3]", box.min[3]);  // θ4min divides ks3 (43)

  if (c.controllers.empty()) v.fail("controllers", "no controller defined");
  const Scalar e0 = s0.position_m - evaluate(c.trajectory, 0).x;
  for (const ControllerSpec& spec : c.controllers) {
    const std::string k = "controllers." + spec.key;
    if (const auto* g = std::get_if<PpnarcGains>(&spec.gains)) {
      validate_arc(v, k, g->arc);
      v.positive(k + ".eta2_s", g->eta2_s);
      v.positive(k + ".eta3_s", g->eta3_s);
      const PerformanceFunctionParams& pf = g->performance;
      v.positive(k + ".performance.rho_inf_m", pf.rho_inf_m);
      v.greater(k + ".performance.rho0_m", pf.rho0_m, "rho_inf_m", pf.rho_inf_m);
      v.positive(k + ".performance.rate_k", pf.rate_k);
      v.positive(k + ".performance.settling_time_s", pf.settling_time_s);
      // Remark 1: the funnel must contain the initial error.
      if (!(std::abs(e0) < pf.rho0_m))
        v.fail(k + ".performance.rho0_m", "|e(0)| = |initial_state.position_m − x1d(0)| = " + format_real(std::abs(e0)) +
                                              " must be < rho0_m = " + format_real(pf.rho0_m) + " (Remark 1)");
      if (!(g->barrier_clip > 0 && g->barrier_clip < 1))
        v.fail(k + ".barrier_clip", format_real(g->barrier_clip) + " must lie in (0, 1)");
    } else if (const auto* g = std::get_if<ArcEsoNnGains>(&spec.gains)) {
      validate_arc(v, k, g->arc);
      v.positive(k + ".observer_bandwidth_rad_s", g->observer_bandwidth_rad_s);
      // Forward Euler keeps the observer's poles at −ω0 stable for ω0·h < 2; ask for margin.
      v.less(k + ".observer_bandwidth_rad_s", g->observer_bandwidth_rad_s, "1/simulation.controller_period_s",
             1 / c.simulation.controller_period_s);
    } else if (const auto* g = std::get_if<PidGains>(&spec.gains)) {
      v.non_negative(k + ".kp_per_m", g->kp_per_m);
      v.non_negative(k + ".ki_per_m_s", g->ki_per_m_s);
      v.non_negative(k + ".kd_s_per_m", g->kd_s_per_m);
      v.positive(k + ".output_limit", g->output_limit);
    }
  }
}

// Copies `base` and lays `over` on top of it, table by table.
inline toml::table merged(const toml::table& base, const toml::table& over) {
  toml::table out = base;
  for (const auto& [k, node] : over) {
    if (node.is_table() && out.get(k) && out.get(k)->is_table())
      out.insert_or_assign(k, merged(*out.get(k)->as_table(), *node.as_table()));
    else
      out.insert_or_assign(k, node);
  }
  return out;
}

// The controllers read as copies of another: (controller, its base).
using ControllerCopies = std::vector<std::pair<std::string, std::string>>;

// A problem a copy inherited from its base (the same key under it, the same
// message, line included) is the base's: reported once, there. Issues from
// index `first` on are looked at.
inline void drop_inherited(std::vector<ConfigIssue>& issues, const ControllerCopies& copies, std::size_t first = 0) {
  std::vector<bool> inherited(issues.size(), false);
  for (const auto& [copy, base] : copies) {
    const std::string from = "controllers." + copy + ".", to = "controllers." + base + ".";
    for (std::size_t i = first; i < issues.size(); ++i) {
      if (issues[i].key.compare(0, from.size(), from) != 0) continue;
      const std::string at_base = to + issues[i].key.substr(from.size());
      inherited[i] = std::any_of(issues.begin() + static_cast<std::ptrdiff_t>(first), issues.end(),
                                 [&](const ConfigIssue& j) {
                                   return j.key == at_base && j.message == issues[i].message && j.file == issues[i].file;
                                 });
    }
  }
  std::size_t kept = 0;
  for (std::size_t i = 0; i < issues.size(); ++i)
    if (!inherited[i]) {
      if (kept != i) issues[kept] = std::move(issues[i]);
      ++kept;
    }
  issues.resize(kept);
}

// A bound's problem (validate(): found on the structs, after reading) with
// the line of its key in `file`, where the file has it: the copy's own, or
// for a key a copy did not set, its base's (an override's value has no line).
inline void add_lines(const toml::table& root, const std::string& file, const ControllerCopies& copies,
                      std::vector<ConfigIssue>& issues, std::size_t first) {
  for (std::size_t i = first; i < issues.size(); ++i) {
    if (issues[i].file != file) continue;
    std::string key = issues[i].key;
    toml::node_view<const toml::node> n = root.at_path(key);
    for (const auto& [copy, base] : copies) {
      const std::string from = "controllers." + copy + ".";
      if (!n && key.compare(0, from.size(), from) == 0)
        n = root.at_path("controllers." + base + "." + key.substr(from.size()));
    }
    if (n && n.node()->source().begin.line) issues[i].message += where(*n.node());
  }
}

inline ControllerCopies read_controllers(const toml::table& root, const std::string& file, CaseConfig& c,
                                         std::vector<ConfigIssue>& issues) {
  const toml::node* node = root.get("controllers");
  if (!node || !node->is_table()) {
    issues.push_back({file, "controllers", "missing table [controllers]"});
    return {};
  }
  const toml::table& all = *node->as_table();
  ControllerCopies copies;
  for (const auto& [k, entry] : all) {
    const std::string key(k.str());
    const std::string path = "controllers." + key;
    if (!entry.is_table()) {
      issues.push_back({file, path, "expected a table" + where(entry)});
      continue;
    }
    // Read in place (a copied toml++ node loses its line); a copy of its base merged with it otherwise.
    const toml::table* t = entry.as_table();
    toml::table with_base;
    std::vector<const toml::table*> origins;
    if (const toml::node* b = t->get("base")) {
      const toml::node* base = b->is_string() ? all.get(b->as_string()->get()) : nullptr;
      if (!base || !base->is_table() || base->as_table()->contains("base")) {
        issues.push_back({file, path + ".base",
                          "must name another controller of this file that has no base itself" + where(*b)});
        continue;
      }
      copies.emplace_back(key, b->as_string()->get());
      with_base = merged(*base->as_table(), *t);
      origins = {t, base->as_table()};
      t = &with_base;
    }
    ControllerSpec spec;
    spec.key = key;
    TomlReader r(*t, path, file, issues, std::move(origins));
    r("type", spec.kind);
    r("label", spec.label);
    switch (spec.kind) {
      case ControllerKind::kPpnarc: spec.gains.emplace<PpnarcGains>(); break;
      case ControllerKind::kArcEsoNn: spec.gains.emplace<ArcEsoNnGains>(); break;
      case ControllerKind::kPid: spec.gains.emplace<PidGains>(); break;
    }
    std::visit([&r](auto& g) { g.visit(r); }, spec.gains);
    r.finish({"base"});
    c.controllers.push_back(std::move(spec));
  }
  drop_inherited(issues, copies);
  return copies;
}

}  // namespace detail

// Parses and validates a scenario from TOML text. `overrides` replace values
// of the file before it is read, and are validated like the file itself.
inline LoadResult load_case_text(const std::string& text, const std::string& file,
                                 const ConfigOverrides& overrides = {}) {
  LoadResult out;
  std::optional<toml::table> root = parse_config_text(text, file, out.issues);
  if (!root) return out;
  apply_overrides(*root, overrides, file, out.issues);
  if (!out.issues.empty()) return out;

  CaseConfig c;
  c.source = file;
  TomlReader r(*root, "", file, out.issues);
  check_schema_version(*root, r, kScenarioSchemaVersion);
  c.visit(r);
  const detail::ControllerCopies copies = detail::read_controllers(*root, file, c, out.issues);
  r.finish({"schema_version", "controllers"});
  // Fields that failed to read keep their (valid) defaults, so the bounds of
  // everything else can still be checked and reported in the same pass.
  const std::size_t read_issues = out.issues.size();
  detail::validate(c, out.issues);
  detail::add_lines(*root, file, copies, out.issues, read_issues);
  detail::drop_inherited(out.issues, copies, read_issues);
  mark_overridden(out.issues, overrides);
  if (out.issues.empty()) out.config = std::move(c);
  return out;
}

// Reads the file and loads it as load_case_text does.
inline LoadResult load_case_file(const std::string& path, const ConfigOverrides& overrides = {}) {
  LoadResult out;
  std::optional<std::string> text = read_config_text(path, out.issues);
  return text ? load_case_text(*text, path, overrides) : out;
}

}  // namespace ehservo
