// Scenario files (firmware_config/cases/*.toml): loading and validation.
//
// Setup only, never on a real-time path: this header allocates, parses and
// builds strings. It never throws to the caller and never exits; every
// problem is returned as a ConfigIssue naming file, key (with its line),
// value and bound, and all of them are collected before anything is run.
//
// The schema is each struct's visit() (one field list, see
// cylinder_params.hpp): TomlReader walks it, so a key is known to the loader
// exactly when it is a field. Every key is required, an unknown key is an
// error, NaN and infinity are rejected, and integers are accepted where a
// real is expected.
//
// Controllers live under [controllers.<KEY>] with `type` and `label`; a
// table with `base = "C1"` starts as a copy of C1's table and overrides what
// it sets, which is how the paper's "other parameters the same as C1" is
// written once.
#pragma once

#include <toml++/toml.h>

#include <cmath>
#include <cstdint>
#include <optional>
#include <set>
#include <fstream>
#include <sstream>
#include <string>
#include <utility>
#include <variant>
#include <vector>

#include "ehservo/arc_eso_nn.hpp"
#include "ehservo/asymmetric_cylinder.hpp"
#include "ehservo/can_map.hpp"
#include "ehservo/cylinder_model.hpp"
#include "ehservo/cylinder_params.hpp"
#include "ehservo/disturbance.hpp"
#include "ehservo/pid.hpp"
#include "ehservo/ppnarc.hpp"
#include "ehservo/reference_trajectory.hpp"
#include "ehservo/simulator.hpp"

namespace ehservo {

inline constexpr std::int64_t kSchemaVersion = 1;

struct InitialState {
  Scalar position_m = 0;
  Scalar velocity_m_s = 0;
  Scalar p1_pa = 0;
  Scalar p2_pa = 0;

  template <class V>
  void visit(V& v) {
    v("position_m", position_m);
    v("velocity_m_s", velocity_m_s);
    v("p1_pa", p1_pa);
    v("p2_pa", p2_pa);
  }

  PlantState plant_state() const noexcept { return PlantState::at(position_m, velocity_m_s, p1_pa, p2_pa); }
};

struct MetricsParams {
  Scalar window_s = 5.0;  // metrics over the last window_s ("the last 5 s")

  template <class V>
  void visit(V& v) {
    v("window_s", window_s);
  }
};

enum class ControllerKind : std::uint8_t { kPpnarc, kArcEsoNn, kPid };

struct ControllerSpec {
  std::string key;    // "C1", …: the paper's label for the case
  std::string label;  // "PPNARC", …
  ControllerKind kind = ControllerKind::kPpnarc;
  std::variant<PpnarcGains, ArcEsoNnGains, PidGains> gains;
};

struct CaseConfig {
  std::string source;  // file the config came from
  std::string name;
  std::string description;
  SimulationParams simulation;
  MetricsParams metrics;
  CylinderParams plant;
  InitialState initial_state;
  Disturbances disturbances;
  TrajectoryParams trajectory;
  CylinderModel controller_model;
  ParameterBox parameter_box;
  std::vector<ControllerSpec> controllers;

  // The scenario's own keys, in file order; the controllers are read apart
  // (their tables differ by type).
  template <class V>
  void visit(V& v) {
    v("name", name);
    v("description", description);
    v.section("simulation", simulation);
    v.section("metrics", metrics);
    v.section("plant", plant);
    v.section("initial_state", initial_state);
    v.section("disturbances", disturbances);
    v.section("trajectory", trajectory);
    v.section("controller_model", controller_model);
    v.section("parameter_box", parameter_box);
  }

  const ControllerSpec* find(const std::string& key) const noexcept {
    for (const auto& c : controllers)
      if (c.key == key) return &c;
    return nullptr;
  }
};

struct ConfigIssue {
  std::string file;
  std::string key;  // dotted path, e.g. plant.mass_kg
  std::string message;

  std::string str() const { return file + ": " + key + ": " + message; }
};

struct LoadResult {
  std::optional<CaseConfig> config;  // set only when issues is empty
  std::vector<ConfigIssue> issues;
};

// ---- names of enumerations -------------------------------------------------

namespace detail {

template <class E>
struct EnumNames;

template <>
struct EnumNames<TrajectoryKind> {
  static constexpr std::pair<const char*, TrajectoryKind> values[] = {{"cosine", TrajectoryKind::kCosine},
                                                                      {"ramped_sine", TrajectoryKind::kRampedSine}};
};
template <>
struct EnumNames<ErrorTransformationKind> {
  static constexpr std::pair<const char*, ErrorTransformationKind> values[] = {
      {"linear", ErrorTransformationKind::kLinear}, {"barrier", ErrorTransformationKind::kBarrier}};
};
template <>
struct EnumNames<SignalEncoding> {
  static constexpr std::pair<const char*, SignalEncoding> values[] = {
      {"int16", SignalEncoding::kInt16}, {"int32", SignalEncoding::kInt32}, {"real32", SignalEncoding::kReal32}};
};
template <>
struct EnumNames<ControllerKind> {
  static constexpr std::pair<const char*, ControllerKind> values[] = {
      {"ppnarc", ControllerKind::kPpnarc}, {"arc_eso_nn", ControllerKind::kArcEsoNn}, {"pid", ControllerKind::kPid}};
};

template <class E>
std::string enum_choices() {
  std::string s;
  for (const auto& [name, value] : EnumNames<E>::values) s += (s.empty() ? "\"" : ", \"") + std::string(name) + "\"";
  return s;
}

template <class E>
const char* enum_name(E e) {
  for (const auto& [name, value] : EnumNames<E>::values)
    if (value == e) return name;
  return "?";
}

template <class T>
struct IsEigenVector : std::false_type {};
template <int N>
struct IsEigenVector<Eigen::Matrix<Scalar, N, 1>> : std::true_type {};

inline std::string format_real(double x) {
  std::ostringstream os;
  os.precision(10);
  os << x;
  return os.str();
}

inline std::string where(const toml::node& n) {
  const auto& b = n.source().begin;
  return b.line ? " (line " + std::to_string(b.line) + ")" : "";
}

}  // namespace detail

// ---- the reader: a visitor that fills a struct from a TOML table ----------

class TomlReader {
 public:
  TomlReader(const toml::table& table, std::string prefix, const std::string& file,
             std::vector<ConfigIssue>& issues)
      : table_(table), prefix_(std::move(prefix)), file_(file), issues_(issues) {}

  // Reports every key of the table that no field consumed.
  void finish(std::initializer_list<const char*> also_known = {}) {
    for (const auto& [k, node] : table_) {
      const std::string key(k.str());
      bool known = seen_.count(key) > 0;
      for (const char* a : also_known) known = known || key == a;
      if (!known) error(key, "unknown key" + detail::where(node));
    }
  }

  template <class T>
  void operator()(const char* key, T& value) {
    seen_.insert(key);
    const toml::node* node = table_.get(key);
    if (!node) {
      error(key, "missing key");
      return;
    }
    read(key, *node, value);
  }

  template <class S>
  void section(const char* key, S& value) {
    seen_.insert(key);
    const toml::node* node = table_.get(key);
    if (!node || !node->is_table()) {
      error(key, node ? "expected a table" + detail::where(*node) : "missing table [" + path(key) + "]");
      return;
    }
    TomlReader sub(*node->as_table(), path(key), file_, issues_);
    value.visit(sub);
    sub.finish();
  }

  void error(const std::string& key, const std::string& message) { issues_.push_back({file_, path(key), message}); }
  std::string path(const std::string& key) const { return prefix_.empty() ? key : prefix_ + "." + key; }

 private:
  void read(const char* key, const toml::node& n, Scalar& out) {
    if (!n.is_number()) return error(key, "expected a number, got " + type_name(n) + detail::where(n));
    const double x = n.is_integer() ? static_cast<double>(n.as_integer()->get()) : n.as_floating_point()->get();
    if (!std::isfinite(x)) return error(key, "must be finite, got " + detail::format_real(x) + detail::where(n));
    out = x;
  }
  void read(const char* key, const toml::node& n, int& out) {
    if (!n.is_integer()) return error(key, "expected an integer, got " + type_name(n) + detail::where(n));
    const std::int64_t v = n.as_integer()->get();
    if (v < -2147483647 || v > 2147483647) return error(key, std::to_string(v) + " does not fit an int" + detail::where(n));
    out = static_cast<int>(v);
  }
  void read(const char* key, const toml::node& n, std::uint64_t& out) {
    if (!n.is_integer() || n.as_integer()->get() < 0)
      return error(key, "expected a non-negative integer" + detail::where(n));
    out = static_cast<std::uint64_t>(n.as_integer()->get());
  }
  void read(const char* key, const toml::node& n, bool& out) {
    if (!n.is_boolean()) return error(key, "expected true or false, got " + type_name(n) + detail::where(n));
    out = n.as_boolean()->get();
  }
  void read(const char* key, const toml::node& n, std::string& out) {
    if (!n.is_string()) return error(key, "expected a string, got " + type_name(n) + detail::where(n));
    out = n.as_string()->get();
  }
  template <class E, std::enable_if_t<std::is_enum_v<E>, int> = 0>
  void read(const char* key, const toml::node& n, E& out) {
    std::string s;
    if (!n.is_string()) return error(key, "expected one of " + detail::enum_choices<E>() + detail::where(n));
    s = n.as_string()->get();
    for (const auto& [name, value] : detail::EnumNames<E>::values)
      if (s == name) {
        out = value;
        return;
      }
    error(key, "\"" + s + "\" is not one of " + detail::enum_choices<E>() + detail::where(n));
  }
  template <class Vec, std::enable_if_t<detail::IsEigenVector<Vec>::value, int> = 0>
  void read(const char* key, const toml::node& n, Vec& out) {
    const toml::array* a = n.as_array();
    if (!a || a->size() != static_cast<std::size_t>(Vec::RowsAtCompileTime))
      return error(key, "expected an array of " + std::to_string(Vec::RowsAtCompileTime) + " numbers" +
                            detail::where(n));
    for (int i = 0; i < Vec::RowsAtCompileTime; ++i) {
      const toml::node& e = *a->get(static_cast<std::size_t>(i));
      if (!e.is_number()) return error(key, "element " + std::to_string(i) + " is not a number" + detail::where(n));
      const double x = e.is_integer() ? static_cast<double>(e.as_integer()->get()) : e.as_floating_point()->get();
      if (!std::isfinite(x))
        return error(key, "element " + std::to_string(i) + " must be finite, got " + detail::format_real(x) +
                              detail::where(n));
      out[i] = x;
    }
  }
  static std::string type_name(const toml::node& n) {
    switch (n.type()) {
      case toml::node_type::string: return "a string";
      case toml::node_type::integer: return "an integer";
      case toml::node_type::floating_point: return "a float";
      case toml::node_type::boolean: return "a boolean";
      case toml::node_type::array: return "an array";
      case toml::node_type::table: return "a table";
      default: return "a date/time";
    }
  }

  const toml::table& table_;
  std::string prefix_;
  const std::string& file_;
  std::vector<ConfigIssue>& issues_;
  std::set<std::string> seen_;
};

// ---- validation: bounds, after every key has been read ---------------------

class Validator {
 public:
  Validator(const std::string& file, std::vector<ConfigIssue>& issues) : file_(file), issues_(issues) {}

  void positive(const std::string& key, Scalar x) {
    if (!(x > 0)) fail(key, detail::format_real(x) + " must be > 0");
  }
  void non_negative(const std::string& key, Scalar x) {
    if (!(x >= 0)) fail(key, detail::format_real(x) + " must be >= 0");
  }
  void less(const std::string& key, Scalar x, const std::string& bound_name, Scalar bound) {
    if (!(x < bound))
      fail(key, detail::format_real(x) + " must be < " + bound_name + " = " + detail::format_real(bound));
  }
  void greater(const std::string& key, Scalar x, const std::string& bound_name, Scalar bound) {
    if (!(x > bound))
      fail(key, detail::format_real(x) + " must be > " + bound_name + " = " + detail::format_real(bound));
  }
  void at_least(const std::string& key, Scalar x, const std::string& bound_name, Scalar bound) {
    if (!(x >= bound))
      fail(key, detail::format_real(x) + " must be >= " + bound_name + " = " + detail::format_real(bound));
  }
  void within(const std::string& key, Scalar x, const std::string& lo_name, Scalar lo, const std::string& hi_name,
              Scalar hi) {
    if (!(x >= lo && x <= hi))
      fail(key, detail::format_real(x) + " must lie in [" + lo_name + ", " + hi_name + "] = [" +
                    detail::format_real(lo) + ", " + detail::format_real(hi) + "]");
  }
  template <int N>
  void positive(const std::string& key, const Eigen::Matrix<Scalar, N, 1>& v) {
    for (int i = 0; i < N; ++i) positive(key + "[" + std::to_string(i) + "]", v[i]);
  }
  template <int N>
  void non_negative(const std::string& key, const Eigen::Matrix<Scalar, N, 1>& v) {
    for (int i = 0; i < N; ++i) non_negative(key + "[" + std::to_string(i) + "]", v[i]);
  }
  void fail(const std::string& key, const std::string& message) { issues_.push_back({file_, key, message}); }

 private:
  const std::string& file_;
  std::vector<ConfigIssue>& issues_;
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
  if (c.simulation.controller_period_s > 0 && c.simulation.duration_s / c.simulation.controller_period_s > 1e8)
    v.fail("simulation.duration_s", "more than 1e8 samples: the trace would not fit in memory");
  v.at_least("metrics.window_s", c.metrics.window_s, "simulation.controller_period_s",
             c.simulation.controller_period_s);
  v.at_least("simulation.duration_s", c.simulation.duration_s, "metrics.window_s", c.metrics.window_s);
  validate_plant(v, c.plant);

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
    if (!(c.trajectory.offset_m - std::abs(c.trajectory.amplitude_m) > lo &&
          c.trajectory.offset_m + std::abs(c.trajectory.amplitude_m) < hi))
      v.fail("trajectory.amplitude_m", "offset ± amplitude reaches " + format_real(reach) +
                                           " m, outside the stroke (" + format_real(lo) + ", " + format_real(hi) +
                                           ") where V1, V2 > 0");
  }

  v.positive("trajectory.frequency_rad_s", c.trajectory.frequency_rad_s);
  v.positive("trajectory.ramp_time_constant_s", c.trajectory.ramp_time_constant_s);

  validate_geometry(v, "controller_model", c.controller_model);
  v.positive("controller_model.min_pressure_drop_pa", c.controller_model.min_pressure_drop_pa);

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

inline void read_controllers(const toml::table& root, const std::string& file, CaseConfig& c,
                             std::vector<ConfigIssue>& issues) {
  const toml::node* node = root.get("controllers");
  if (!node || !node->is_table()) {
    issues.push_back({file, "controllers", "missing table [controllers]"});
    return;
  }
  const toml::table& all = *node->as_table();
  for (const auto& [k, entry] : all) {
    const std::string key(k.str());
    const std::string path = "controllers." + key;
    if (!entry.is_table()) {
      issues.push_back({file, path, "expected a table" + where(entry)});
      continue;
    }
    toml::table t = *entry.as_table();
    if (const toml::node* b = t.get("base")) {
      const toml::node* base = b->is_string() ? all.get(b->as_string()->get()) : nullptr;
      if (!base || !base->is_table() || base->as_table()->contains("base")) {
        issues.push_back({file, path + ".base",
                          "must name another controller of this file that has no base itself" + where(*b)});
        continue;
      }
      t = merged(*base->as_table(), t);
    }
    ControllerSpec spec;
    spec.key = key;
    TomlReader r(t, path, file, issues);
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
}

// Sets `dotted.key = value` in the table, creating nothing: an override of a
// key that does not exist is an error like any unknown key.
inline bool apply_override(toml::table& root, const std::string& dotted, const toml::node& value) {
  toml::table* t = &root;
  std::size_t start = 0;
  for (;;) {
    const std::size_t dot = dotted.find('.', start);
    const std::string part = dotted.substr(start, dot == std::string::npos ? std::string::npos : dot - start);
    toml::node* n = t->get(part);
    if (!n) return false;
    if (dot == std::string::npos) {
      t->insert_or_assign(part, value);
      return true;
    }
    if (!n->is_table()) return false;
    t = n->as_table();
    start = dot + 1;
  }
}

}  // namespace detail

// A dotted key and a TOML value as text: {"simulation.controller_period_s", "5e-5"}.
using ConfigOverrides = std::vector<std::pair<std::string, std::string>>;

// Parses and validates a scenario from TOML text. `overrides` replace values
// of the file before it is read, and are validated like the file itself.
inline LoadResult load_case_text(const std::string& text, const std::string& file,
                                 const ConfigOverrides& overrides = {}) {
  LoadResult out;
  toml::table root;
  try {
    root = toml::parse(text, file);
  } catch (const toml::parse_error& e) {
    const auto& b = e.source().begin;
    out.issues.push_back({file, "line " + std::to_string(b.line) + ", column " + std::to_string(b.column),
                          "TOML syntax error: " + std::string(e.description())});
    return out;
  }
  for (const auto& [key, value] : overrides) {
    toml::table holder;
    try {
      holder = toml::parse("value = " + value);
    } catch (const toml::parse_error& e) {
      out.issues.push_back({file, key, "override value '" + value + "' is not TOML: " + std::string(e.description())});
      continue;
    }
    if (!detail::apply_override(root, key, *holder.get("value")))
      out.issues.push_back({file, key, "override of a key the file does not have"});
  }
  if (!out.issues.empty()) return out;

  CaseConfig c;
  c.source = file;
  TomlReader r(root, "", file, out.issues);
  if (const toml::node* v = root.get("schema_version"); !v || !v->is_integer())
    r.error("schema_version", v ? "expected an integer" : "missing key");
  else if (v->as_integer()->get() != kSchemaVersion)
    r.error("schema_version", std::to_string(v->as_integer()->get()) + " is not supported; this build reads " +
                                  std::to_string(kSchemaVersion));
  c.visit(r);
  detail::read_controllers(root, file, c, out.issues);
  r.finish({"schema_version", "controllers"});
  // Fields that failed to read keep their (valid) defaults, so the bounds of
  // everything else can still be checked and reported in the same pass.
  detail::validate(c, out.issues);
  if (out.issues.empty()) out.config = std::move(c);
  return out;
}



// Reads the file and loads it as load_case_text does.
inline LoadResult load_case_file(const std::string& path, const ConfigOverrides& overrides = {}) {
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    LoadResult out;
    out.issues.push_back({path, "(file)", "cannot be opened"});
    return out;
  }
  std::ostringstream text;
  text << in.rdbuf();
  return load_case_text(text.str(), path, overrides);
}

// ---- the rig: a scenario plus the CANopen network (firmware_config/rig/) ----

struct RigConfig {
  std::string source;
  std::string name;
  std::string scenario_file;  // as written, relative to the rig file
  std::string controller;     // key of the scenario's controller the node runs
  CanMap can;
  CaseConfig scenario;
};

struct RigLoadResult {
  std::optional<RigConfig> config;
  std::vector<ConfigIssue> issues;
};

namespace detail {

inline void validate_signal(Validator& v, const std::string& k, const PdoSignal& s, int dlc) {
  if (s.byte_offset < 0 || s.byte_offset + encoded_size(s.encoding) > dlc)
    v.fail(k + ".byte_offset", std::to_string(s.byte_offset) + " + " + std::to_string(encoded_size(s.encoding)) +
                                   " bytes must fit in the PDO's tpdo_dlc = " + std::to_string(dlc));
  if (!(s.scale != 0)) v.fail(k + ".scale", "must not be 0");
  v.less(k + ".plausible_min", s.plausible_min, "plausible_max", s.plausible_max);
}

inline void validate_can_map(Validator& v, const CanMap& m, Scalar controller_period_s) {
  const BusParams& b = m.bus;
  v.positive("bus.bitrate_bit_s", b.bitrate_bit_s);
  v.positive("bus.sync_period_s", b.sync_period_s);
  v.positive("bus.heartbeat_period_s", b.heartbeat_period_s);
  v.positive("bus.enable_timeout_s", b.enable_timeout_s);
  v.positive("bus.max_bus_load", b.max_bus_load);
  if (b.stale_sync_periods < 1) v.fail("bus.stale_sync_periods", std::to_string(b.stale_sync_periods) + " must be >= 1");
  if (std::abs(controller_period_s - b.sync_period_s) > 1e-12 * b.sync_period_s)
    v.fail("bus.sync_period_s", format_real(b.sync_period_s) + " must equal the scenario's controller_period_s = " +
                                    format_real(controller_period_s) + ": the gains are for that period");

  struct Named {
    std::string key;
    const DeviceParams* d;
  };
  const Named devices[] = {{"valve", &m.valve.device},
                           {"position_sensor", &m.position_sensor.device},
                           {"pressure_p1", &m.pressure_p1.device},
                           {"pressure_p2", &m.pressure_p2.device}};
  std::vector<std::pair<int, std::string>> ids{{b.controller_node_id, "bus.controller_node_id"}};
  std::vector<std::pair<int, std::string>> cobs{{0x080, "SYNC (0x080)"},
                                                {0x080 + b.controller_node_id, "the controller's EMCY"},
                                                {0x700 + b.controller_node_id, "the controller's heartbeat"},
                                                {m.valve.rpdo_cob_id, "valve.rpdo_cob_id"}};
  for (const Named& n : devices) {
    const DeviceParams& d = *n.d;
    ids.push_back({d.node_id, n.key + ".node_id"});
    cobs.push_back({d.tpdo_cob_id, n.key + ".tpdo_cob_id"});
    cobs.push_back({0x700 + d.node_id, n.key + "'s heartbeat"});
    if (d.tpdo_dlc < 1 || d.tpdo_dlc > 8)
      v.fail(n.key + ".tpdo_dlc", std::to_string(d.tpdo_dlc) + " must lie in [1, 8]");
    v.positive(n.key + ".heartbeat_period_s", d.heartbeat_period_s);
    v.greater(n.key + ".heartbeat_timeout_s", d.heartbeat_timeout_s, "heartbeat_period_s", d.heartbeat_period_s);
  }
  for (const auto& [id, key] : ids)
    if (id < 1 || id > 127) v.fail(key, std::to_string(id) + " must lie in [1, 127]");
  for (std::size_t i = 0; i < ids.size(); ++i)
    for (std::size_t j = i + 1; j < ids.size(); ++j)
      if (ids[i].first == ids[j].first) v.fail(ids[j].second, "node id " + std::to_string(ids[j].first) + " already used by " + ids[i].second);
  for (const auto& [cob, key] : cobs)
    if (cob < 1 || cob > 0x7FF) v.fail(key, std::to_string(cob) + " is not an 11-bit COB-ID in [1, 0x7FF]");
  for (std::size_t i = 0; i < cobs.size(); ++i)
    for (std::size_t j = i + 1; j < cobs.size(); ++j)
      if (cobs[i].first == cobs[j].first)
        v.fail(cobs[j].second, "COB-ID " + std::to_string(cobs[j].first) + " already used by " + cobs[i].second);

  if (m.valve.device.tpdo_dlc != 4)
    v.fail("valve.tpdo_dlc", std::to_string(m.valve.device.tpdo_dlc) + " must be 4 (status word + actual spool)");
  v.positive("valve.full_scale_command", m.valve.full_scale_command);
  v.positive("valve.plausible_spool_max", m.valve.plausible_spool_max);
  validate_signal(v, "position_sensor.position", m.position_sensor.position, m.position_sensor.device.tpdo_dlc);
  validate_signal(v, "position_sensor.velocity", m.position_sensor.velocity, m.position_sensor.device.tpdo_dlc);
  validate_signal(v, "pressure_p1.pressure", m.pressure_p1.pressure, m.pressure_p1.device.tpdo_dlc);
  validate_signal(v, "pressure_p2.pressure", m.pressure_p2.pressure, m.pressure_p2.device.tpdo_dlc);
  if (b.bitrate_bit_s > 0 && b.sync_period_s > 0) {
    const Scalar load = predicted_bus_load(m);
    if (!(load <= b.max_bus_load))
      v.fail("bus.sync_period_s", "predicted worst-case bus load " + format_real(load) + " exceeds max_bus_load = " +
                                      format_real(b.max_bus_load));
  }
}

}  // namespace detail

// Loads a rig file and the scenario it names (path relative to the rig
// file), and validates both and how they fit together.
inline RigLoadResult load_rig_file(const std::string& path, const ConfigOverrides& scenario_overrides = {}) {
  RigLoadResult out;
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    out.issues.push_back({path, "(file)", "cannot be opened"});
    return out;
  }
  std::ostringstream text;
  text << in.rdbuf();
  toml::table root;
  try {
    root = toml::parse(text.str(), path);
  } catch (const toml::parse_error& e) {
    const auto& b = e.source().begin;
    out.issues.push_back({path, "line " + std::to_string(b.line) + ", column " + std::to_string(b.column),
                          "TOML syntax error: " + std::string(e.description())});
    return out;
  }
  RigConfig c;
  c.source = path;
  TomlReader r(root, "", path, out.issues);
  std::int64_t version = 0;
  if (const toml::node* v = root.get("schema_version"); v && v->is_integer()) version = v->as_integer()->get();
  if (version != kSchemaVersion)
    r.error("schema_version", "must be " + std::to_string(kSchemaVersion));
  r("name", c.name);
  r("scenario", c.scenario_file);
  r("controller", c.controller);
  c.can.visit(r);
  r.finish({"schema_version"});
  if (!c.scenario_file.empty()) {
    const std::size_t slash = path.find_last_of('/');
    const std::string dir = slash == std::string::npos ? "" : path.substr(0, slash + 1);
    const std::string scenario_path = (!c.scenario_file.empty() && c.scenario_file[0] == '/') ? c.scenario_file
                                                                                               : dir + c.scenario_file;
    LoadResult s = load_case_file(scenario_path, scenario_overrides);
    out.issues.insert(out.issues.end(), s.issues.begin(), s.issues.end());
    if (s.config) {
      c.scenario = std::move(*s.config);
      if (!c.scenario.find(c.controller))
        out.issues.push_back({path, "controller", "\"" + c.controller + "\" is not a controller of " + scenario_path});
    }
  }
  Validator v(path, out.issues);
  detail::validate_can_map(v, c.can, c.scenario.simulation.controller_period_s);
  if (out.issues.empty()) out.config = std::move(c);
  return out;
}

}  // namespace ehservo
