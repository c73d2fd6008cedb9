#include "bind.hpp"
#include "ehservo/can/can_map.hpp"

namespace ehservo::python {
namespace {

py::handle config_error_type() {
  static py::handle type = PyErr_NewExceptionWithDoc(
      "ehservo._core.ConfigError",
      "A scenario file failed to load. `issues` lists every problem as (file, key, message); nothing was run.",
      PyExc_ValueError, nullptr);
  return type;
}

}  // namespace

// Loaders and loaded configurations: ConfigError, scenarios (CaseConfig) and
// rigs (RigConfig), config/*.hpp.

[[noreturn]] void raise_config_error(const std::vector<ConfigIssue>& issues) {
  std::string message = std::to_string(issues.size()) + (issues.size() == 1 ? " problem" : " problems") + ":";
  py::list list;
  for (const ConfigIssue& i : issues) {
    message += "\n  " + i.str();
    list.append(py::make_tuple(i.file, i.key, i.message));
  }
  py::object exc = py::reinterpret_borrow<py::object>(config_error_type())(message);
  exc.attr("issues") = list;
  PyErr_SetObject(config_error_type().ptr(), exc.ptr());
  throw py::error_already_set();
}

namespace {

py::dict to_dict(const CaseConfig& c) {
  CaseConfig copy = c;  // visit() takes non-const references
  DictWriter w;
  w.out["schema_version"] = kScenarioSchemaVersion;
  copy.visit(w);
  py::dict controllers;
  for (ControllerSpec& spec : copy.controllers) {
    DictWriter cw;
    cw.out["type"] = detail::enum_name(spec.kind);
    cw.out["label"] = spec.label;
    std::visit([&cw](auto& g) { g.visit(cw); }, spec.gains);
    controllers[py::str(spec.key)] = cw.out;
  }
  w.out["controllers"] = controllers;
  return w.out;
}

LoadResult checked(LoadResult r) {
  if (!r.issues.empty()) raise_config_error(r.issues);
  return r;
}

}  // namespace

const CaseConfig& config_of(const py::object& config) { return config.cast<const CaseConfig&>(); }

void bind_config(py::module_& m) {
  m.add_object("ConfigError", config_error_type());

  py::class_<CaseConfig>(m, "CaseConfig", "A validated scenario (firmware_config/cases/*.toml).")
      .def_readonly("source", &CaseConfig::source)
      .def_readonly("name", &CaseConfig::name)
      .def_readonly("description", &CaseConfig::description)
      .def_property_readonly("controller_keys",
                             [](const CaseConfig& c) {
                               std::vector<std::string> keys;
                               for (const auto& s : c.controllers) keys.push_back(s.key);
                               return keys;
                             })
      .def(
          "label",
          [](const CaseConfig& c, const std::string& key) {
            const ControllerSpec* s = c.find(key);
            if (!s) throw py::key_error("no controller '" + key + "' in " + c.source);
            return s->label;
          },
          py::arg("key"))
      .def_property_readonly("duration_s", [](const CaseConfig& c) { return c.simulation.duration_s; })
      .def_property_readonly("controller_period_s",
                             [](const CaseConfig& c) { return c.simulation.controller_period_s; })
      .def_property_readonly("metrics_window_s", [](const CaseConfig& c) { return c.metrics.window_s; })
      .def_property_readonly(
          "settle_bound_m",
          [](const CaseConfig& c) -> std::optional<Scalar> {
            const Scalar b = settle_bound_m(c);
            return std::isnan(b) ? std::nullopt : std::optional<Scalar>(b);
          },
          "ρ∞ of the settle time: C1's performance.rho_inf_m, else the first controller's; None if none has one.")
      .def_property_readonly("theta_true", [](const CaseConfig& c) { return ParameterVector(c.plant.theta()); },
                             "θ of the simulated plant's physics, eq. (5).")
      .def_property_readonly("theta_min", [](const CaseConfig& c) { return ParameterVector(c.parameter_box.min); })
      .def_property_readonly("theta_max", [](const CaseConfig& c) { return ParameterVector(c.parameter_box.max); })
      .def("to_dict", &to_dict, "Every value of the scenario, as nested dicts in file order.");

  m.def(
      "load_case",
      [](const std::string& path, const ConfigOverrides& overrides) {
        return *checked(load_case_file(path, overrides)).config;
      },
      py::arg("path"), py::arg("overrides") = ConfigOverrides{},
      "Loads and validates a scenario file. overrides: [(dotted_key, toml_value_text)], applied before "
      "validation. Raises ConfigError listing every problem.");
  m.def(
      "load_case_text",
      [](const std::string& text, const std::string& name, const ConfigOverrides& overrides) {
        return *checked(load_case_text(text, name, overrides)).config;
      },
      py::arg("text"), py::arg("name") = "<string>", py::arg("overrides") = ConfigOverrides{},
      "As load_case, from TOML text; `name` stands for the file in messages.");

  py::class_<RigConfig>(m, "RigConfig", "A validated rig: the CANopen network and the scenario it runs.")
      .def_readonly("source", &RigConfig::source)
      .def_readonly("name", &RigConfig::name)
      .def_readonly("can_interface", &RigConfig::can_interface, "The SocketCAN interface the rig is wired to.")
      .def_readonly("controller", &RigConfig::controller)
      .def_readonly("scenario", &RigConfig::scenario)
      .def_property_readonly("predicted_bus_load", [](const RigConfig& r) { return predicted_bus_load(r.can); },
                             "Worst-case bus load of one control period (SYNC, RPDO, TPDOs, heartbeats).")
      .def(
          "can_map",
          [](const RigConfig& r) {
            CanMap copy = r.can;
            DictWriter w;
            copy.visit(w);
            return w.out;
          },
          "The CANopen network, as nested dicts in file order.");

  m.def(
      "load_rig",
      [](const std::string& path, const ConfigOverrides& scenario_overrides) {
        RigLoadResult r = load_rig_file(path, scenario_overrides);
        if (!r.issues.empty()) raise_config_error(r.issues);
        return *r.config;
      },
      py::arg("path"), py::arg("scenario_overrides") = ConfigOverrides{},
      "Loads and validates a rig file and its scenario. Raises ConfigError listing every problem.");

  py::class_<ExcitationConfig>(m, "ExcitationConfig",
                               "A validated excitation plan (config/excitation_file.hpp): its steps and the safety "
                               "envelope the node enforces.")
      .def_readonly("source", &ExcitationConfig::source)
      .def_readonly("name", &ExcitationConfig::name)
      .def_readonly("description", &ExcitationConfig::description)
      .def_property_readonly("duration_s", [](const ExcitationConfig& c) { return c.plan.duration_s(); },
                             "Every step's length, summed: how long the plan runs once the node is running.")
      .def_property_readonly(
          "steps",
          [](const ExcitationConfig& c) {
            py::list steps;
            const char* kinds[] = {"direction_check", "open", "closed"};
            const char* signals[] = {"multisine", "prbs", "chirp"};
            for (int i = 0; i < c.plan.step_count; ++i) {
              const ExcitationStep& s = c.plan.steps[i];
              py::dict d;
              d["loop"] = kinds[static_cast<int>(s.kind)];
              d["duration_s"] = s.duration_s();
              if (s.kind != ExcitationStepKind::kDirectionCheck) {
                d["signal"] = signals[static_cast<int>(s.signal.kind)];
                d["band_hz"] = py::make_tuple(s.signal.band_low_hz, s.signal.band_high_hz);
              }
              steps.append(d);
            }
            return steps;
          },
          "The steps in order: loop (direction_check, open, closed), duration_s, and the signal and band.")
      .def_property_readonly(
          "envelope",
          [](const ExcitationConfig& c) {
            const SafetyEnvelope& e = c.envelope;
            py::dict d;
            d["position_min_m"] = e.position_min_m;
            d["position_max_m"] = e.position_max_m;
            d["velocity_max_m_s"] = e.velocity_max_m_s;
            d["pressure_min_pa"] = e.pressure_min_pa;
            d["pressure_max_pa"] = e.pressure_max_pa;
            d["command_max"] = e.command_max;
            d["command_rate_max_per_s"] = e.command_rate_max_per_s;
            return d;
          },
          "The envelope as the node enforces it (the window is the end stops less the margin).");

  m.def(
      "load_excitation",
      [](const std::string& path, const RigConfig& rig, const ConfigOverrides& overrides) {
        ExcitationLoadResult r = load_excitation_file(path, rig, overrides);
        if (!r.issues.empty()) raise_config_error(r.issues);
        return *r.config;
      },
      py::arg("path"), py::arg("rig"), py::arg("overrides") = ConfigOverrides{},
      "Loads an excitation plan and checks it against the rig it runs on. Raises ConfigError listing every "
      "problem.");
}

}  // namespace ehservo::python
