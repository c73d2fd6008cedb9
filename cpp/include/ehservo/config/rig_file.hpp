// Rig files (firmware_config/rig/*.toml): the CANopen network of a test
// rig or a machine, the CAN interface it is wired to, and the scenario it
// runs (plant, trajectory, gains), loaded and validated together; and the
// controller node built from them. Setup only; see toml_reader.hpp for the
// rules every configuration file follows.
#pragma once

#include <toml++/toml.h>

#include <cctype>
#include <cmath>
#include <optional>
#include <string>
#include <utility>
#include <variant>
#include <vector>

#include "ehservo/can/can_map.hpp"
#include "ehservo/can/controller_node.hpp"
#include "ehservo/config/scenario_file.hpp"
#include "ehservo/config/toml_reader.hpp"
#include "ehservo/control/any_controller.hpp"
#include "ehservo/control/ppnarc.hpp"
#include "ehservo/sim/scenario.hpp"

namespace ehservo {

struct RigConfig {
  std::string source;
  std::string name;
  std::string can_interface;  // the SocketCAN interface the rig is wired to (ehservo-rt --can overrides it)
  std::string scenario_file;  // as written, relative to the rig file
  std::string controller;     // key of the scenario's controller the node runs
  CanMap can;
  CaseConfig scenario;

  const ControllerSpec& controller_spec() const { return *scenario.find(controller); }
};

struct RigLoadResult {
  std::optional<RigConfig> config;
  std::vector<ConfigIssue> issues;
};

namespace detail {

inline void validate_signal(Validator& v, const std::string& k, const PdoSignal& s, int dlc) {
  if (s.object_index < 0x1000 || s.object_index > 0xFFFF)
    v.fail(k + ".object_index", std::to_string(s.object_index) + " must lie in [0x1000, 0xFFFF]");
  if (s.object_subindex < 0 || s.object_subindex > 0xFF)
    v.fail(k + ".object_subindex", std::to_string(s.object_subindex) + " must lie in [0, 255]");
  if (s.byte_offset < 0 || s.byte_offset + encoded_size(s.encoding) > dlc)
    v.fail(k + ".byte_offset", std::to_string(s.byte_offset) + " + " + std::to_string(encoded_size(s.encoding)) +
                                   " bytes must fit in the PDO's tpdo_dlc = " + std::to_string(dlc));
  if (!(s.scale != 0)) v.fail(k + ".scale", "must not be 0");
  v.less(k + ".plausible_min", s.plausible_min, "plausible_max", s.plausible_max);
}

// controller_period_s: the scenario's, when it loaded (else it is not checked against).
inline void validate_can_map(Validator& v, const CanMap& m, std::optional<Scalar> controller_period_s) {
  const BusParams& b = m.bus;
  v.positive("bus.bitrate_bit_s", b.bitrate_bit_s);
  v.positive("bus.sync_period_s", b.sync_period_s);
  v.positive("bus.heartbeat_period_s", b.heartbeat_period_s);
  v.positive("bus.boot_time_s", b.boot_time_s);
  v.positive("bus.enable_timeout_s", b.enable_timeout_s);
  v.positive("bus.max_bus_load", b.max_bus_load);
  if (b.stale_sync_periods < 1) v.fail("bus.stale_sync_periods", std::to_string(b.stale_sync_periods) + " must be >= 1");
  if (controller_period_s && std::abs(*controller_period_s - b.sync_period_s) > 1e-12 * b.sync_period_s)
    v.fail("bus.sync_period_s", format_real(b.sync_period_s) + " must equal the scenario's controller_period_s = " +
                                    format_real(*controller_period_s) + ": the gains are for that period");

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
    for (const auto& [value, key] : {std::pair{d.device_type, ".device_type"}, std::pair{d.vendor_id, ".vendor_id"},
                                     std::pair{d.product_code, ".product_code"}})
      if (value > 0xFFFFFFFFu) v.fail(n.key + key, std::to_string(value) + " does not fit the 32 bits of its object");
    if (n.d == &m.valve.device && (d.device_type & 0xFFFF) != 408)
      v.fail(n.key + ".device_type", std::to_string(d.device_type) + " is not a CiA 408 valve: the low 16 bits of "
                                         "0x1000 must be 408 (0x0198), they are " +
                                         std::to_string(d.device_type & 0xFFFF));
    if (!(d.heartbeat_period_s * 1000 <= 65535))
      v.fail(n.key + ".heartbeat_period_s", format_real(d.heartbeat_period_s) + " s does not fit 0x1017's 16-bit ms");
    ids.push_back({d.node_id, n.key + ".node_id"});
    cobs.push_back({d.tpdo_cob_id, n.key + ".tpdo_cob_id"});
    cobs.push_back({0x700 + d.node_id, n.key + "'s heartbeat"});
    if (d.tpdo_dlc < 1 || d.tpdo_dlc > 8)
      v.fail(n.key + ".tpdo_dlc", std::to_string(d.tpdo_dlc) + " must lie in [1, 8]");
    v.positive(n.key + ".heartbeat_period_s", d.heartbeat_period_s);
    v.greater(n.key + ".heartbeat_timeout_s", d.heartbeat_timeout_s, "heartbeat_period_s", d.heartbeat_period_s);
    // CiA 301: a consumer time shorter than the producer's period trips on a healthy bus.
    v.greater(n.key + ".consumer_heartbeat_time_s", d.consumer_heartbeat_time_s, "bus.heartbeat_period_s",
              b.heartbeat_period_s);
    if (!(d.consumer_heartbeat_time_s * 1000 <= 65535))
      v.fail(n.key + ".consumer_heartbeat_time_s",
             format_real(d.consumer_heartbeat_time_s) + " s does not fit 0x1016's 16-bit time in ms");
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
  // The node maps the signals in byte order from byte 0: they must tile the PDO.
  const PdoSignal& pos = m.position_sensor.position;
  const PdoSignal& vel = m.position_sensor.velocity;
  const PdoSignal& first = pos.byte_offset <= vel.byte_offset ? pos : vel;
  const PdoSignal& second = pos.byte_offset <= vel.byte_offset ? vel : pos;
  if (first.byte_offset != 0 || second.byte_offset != encoded_size(first.encoding) ||
      second.byte_offset + encoded_size(second.encoding) != m.position_sensor.device.tpdo_dlc)
    v.fail("position_sensor.tpdo_dlc", "position and velocity must fill the PDO from byte 0 without a gap");
  for (const auto& [p, key] : {std::pair{&m.pressure_p1, "pressure_p1"}, std::pair{&m.pressure_p2, "pressure_p2"}})
    if (p->pressure.byte_offset != 0 || encoded_size(p->pressure.encoding) != p->device.tpdo_dlc)
      v.fail(std::string(key) + ".tpdo_dlc", "the pressure must fill the PDO from byte 0");
  for (const auto& [mode, key] : {std::pair{m.valve.device_mode, "valve.device_mode"},
                                  std::pair{m.valve.control_mode, "valve.control_mode"}})
    if (mode < -128 || mode > 127) v.fail(key, std::to_string(mode) + " does not fit its INTEGER8 object");
  v.positive("bus.sdo_timeout_s", b.sdo_timeout_s);
  const SupervisionParams& sv = m.supervision;
  // The first answer that can confirm comes before the tick two periods after the first safe RPDO.
  if (sv.safe_state_periods < 2)
    v.fail("supervision.safe_state_periods", std::to_string(sv.safe_state_periods) +
                                                 " must be >= 2: the valve's first answer to the safe RPDO can come "
                                                 "only before the second tick after it");
  const VendorSetting& reaction = m.valve.consumer_timeout_reaction;
  const std::string rk = "valve.consumer_timeout_reaction";
  if (reaction.object_index != 0 && (reaction.object_index < 0x2000 || reaction.object_index > 0x5FFF))
    v.fail(rk + ".object_index", std::to_string(reaction.object_index) +
                                     " must be 0 (the valve has none) or a manufacturer-specific object in "
                                     "[0x2000, 0x5FFF]");
  if (reaction.object_subindex < 0 || reaction.object_subindex > 0xFF)
    v.fail(rk + ".object_subindex", std::to_string(reaction.object_subindex) + " must lie in [0, 255]");
  if (reaction.size != 1 && reaction.size != 2 && reaction.size != 4)
    v.fail(rk + ".size", std::to_string(reaction.size) + " must be 1, 2 or 4 bytes");
  else if (reaction.value >= (std::uint64_t{1} << (8 * reaction.size)))
    v.fail(rk + ".value", std::to_string(reaction.value) + " does not fit its " + std::to_string(reaction.size) +
                              " byte" + (reaction.size == 1 ? "" : "s"));
  if (sv.read_error_limit < 1)
    v.fail("supervision.read_error_limit", std::to_string(sv.read_error_limit) + " must be >= 1");
  v.positive("supervision.spool_following_band", sv.spool_following_band);
  v.non_negative("supervision.spool_following_time_s", sv.spool_following_time_s);
  v.positive("supervision.position_following_band_m", sv.position_following_band_m);
  v.non_negative("supervision.position_following_time_s", sv.position_following_time_s);
  v.non_negative("approach.max_start_error_m", m.approach.max_start_error_m);
  v.positive("approach.speed_m_s", m.approach.speed_m_s);
  v.positive("approach.min_time_s", m.approach.min_time_s);
  if (b.bitrate_bit_s > 0 && b.sync_period_s > 0) {
    const Scalar load = predicted_bus_load(m);
    if (!(load <= b.max_bus_load))
      v.fail("bus.sync_period_s", "predicted worst-case bus load " + format_real(load) + " exceeds max_bus_load = " +
                                      format_real(b.max_bus_load));
  }
}

// A Linux network interface name: 1 to IFNAMSIZ − 1 = 15 bytes, no '/',
// no white space (dev_valid_name() of the kernel).
inline void validate_interface_name(Validator& v, const std::string& k, const std::string& name) {
  bool ok = !name.empty() && name.size() <= 15 && name != "." && name != "..";
  for (const char ch : name) ok = ok && ch != '/' && ch != ':' && !std::isspace(static_cast<unsigned char>(ch));
  if (!ok) v.fail(k, "\"" + name + "\" is not a network interface name (1-15 characters, no '/', ':' or spaces)");
}

}  // namespace detail

// Loads a rig file and the scenario it names (path relative to the rig
// file), and validates both and how they fit together.
inline RigLoadResult load_rig_file(const std::string& path, const ConfigOverrides& scenario_overrides = {}) {
  RigLoadResult out;
  std::optional<std::string> text = read_config_text(path, out.issues);
  std::optional<toml::table> root = text ? parse_config_text(*text, path, out.issues) : std::nullopt;
  if (!root) return out;
  RigConfig c;
  c.source = path;
  TomlReader r(*root, "", path, out.issues);
  check_schema_version(*root, r, kRigSchemaVersion);
  r("name", c.name);
  r("can_interface", c.can_interface);
  r("scenario", c.scenario_file);
  r("controller", c.controller);
  c.can.visit(r);
  r.finish({"schema_version"});
  const std::size_t read_issues = out.issues.size();
  Validator v(path, out.issues);
  if (const toml::node* n = root->get("can_interface"); n && n->is_string())  // else reported as read
    detail::validate_interface_name(v, "can_interface", c.can_interface);
  std::optional<Scalar> scenario_period_s;
  if (const toml::node* n = root->get("scenario"); n && n->is_string() && c.scenario_file.empty())
    v.fail("scenario", "must name the scenario file (a path relative to this file)");
  if (!c.scenario_file.empty()) {
    const std::size_t slash = path.find_last_of('/');
    const std::string dir = slash == std::string::npos ? "" : path.substr(0, slash + 1);
    const std::string scenario_path = c.scenario_file[0] == '/' ? c.scenario_file : dir + c.scenario_file;
    LoadResult s = load_case_file(scenario_path, scenario_overrides);
    out.issues.insert(out.issues.end(), s.issues.begin(), s.issues.end());
    if (s.config) {
      c.scenario = std::move(*s.config);
      scenario_period_s = c.scenario.simulation.controller_period_s;
      // Remark 1: the start error the node hands its controller must lie inside the funnel.
      if (const ControllerSpec* spec = c.scenario.find(c.controller))
        if (const auto* g = std::get_if<PpnarcGains>(&spec->gains))
          if (!(c.can.approach.max_start_error_m < g->performance.rho0_m))
            out.issues.push_back({path, "approach.max_start_error_m",
                                  detail::format_real(c.can.approach.max_start_error_m) + " must be < rho0_m = " +
                                      detail::format_real(g->performance.rho0_m) + " of controller " + c.controller +
                                      " (Remark 1: the start error must lie inside the funnel)"});
      const Scalar limit = c.scenario.controller_model.command_limit;
      if (limit != c.can.valve.full_scale_command)
        out.issues.push_back({path, "valve.full_scale_command",
                              detail::format_real(c.can.valve.full_scale_command) + " must equal the scenario's " +
                                  "controller_model.command_limit = " + detail::format_real(limit) +
                                  ": the controllers' idea of the valve's full opening"});
      if (!c.scenario.find(c.controller))
        out.issues.push_back({path, "controller", "\"" + c.controller + "\" is not a controller of " + scenario_path});
    }
  }
  detail::validate_can_map(v, c.can, scenario_period_s);
  detail::add_lines(*root, path, {}, out.issues, read_issues);
  if (out.issues.empty()) out.config = std::move(c);
  return out;
}

// The rig's controller node: its network map, its scenario's trajectory and
// controller, sampled at the SYNC period. Setup: allocates nothing after it
// returns.
inline ControllerNode<AnyController> make_controller_node(const RigConfig& rig) {
  return ControllerNode<AnyController>(rig.can, rig.scenario.trajectory,
                                       make_controller(rig.scenario, rig.controller_spec(), rig.can.bus.sync_period_s));
}

}  // namespace ehservo
