#include <memory>

#include "bind.hpp"
#include "ehservo/scenario.hpp"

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
  w.out["schema_version"] = kSchemaVersion;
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

struct SimulationResult {
  Trace trace;
  std::string controller;
  std::string label;
};

}  // namespace

const CaseConfig& config_of(const py::object& config) { return config.cast<const CaseConfig&>(); }

void bind_sim(py::module_& m) {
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

  m.def(
      "reference_at",
      [](const py::object& config, Scalar t) {
        const Reference r = evaluate(config_of(config).trajectory, t);
        return Vector4(r.x, r.v, r.a, r.j);
      },
      py::arg("config"), py::arg("t_s"), "[x1d_m, v_m_s, a_m_s2, jerk_m_s3] of the scenario's trajectory at t_s.");

  m.def(
      "reference_samples",
      [](const py::object& config) {
        const CaseConfig& c = config_of(config);
        const Scalar h = c.simulation.controller_period_s;
        const Eigen::Index n = c.simulation.samples();
        Eigen::Matrix<Scalar, Eigen::Dynamic, 4, Eigen::RowMajor> out(n, 4);
        ReferenceGrid grid(c.trajectory, h);
        for (Eigen::Index k = 0; k < n; ++k) {
          const Reference r = grid.at(static_cast<Scalar>(k) * h);
          out.row(k) << r.x, r.v, r.a, r.j;
        }
        return out;
      },
      py::arg("config"),
      "samples × [x1d_m, v_m_s, a_m_s2, jerk_m_s3]: the reference simulate() feeds the controllers, sample by sample "
      "(along the run's grid; reference_at evaluates afresh and agrees to the rounding of ωt).");

  m.attr("TRACE_CHANNELS") = [] {
    py::list names;
    for (const char* n : kTraceChannelNames) names.append(n);
    return py::tuple(names);
  }();

  py::class_<SimulationResult>(m, "SimulationResult", "One closed-loop run: the trace and how it ended.")
      .def_readonly("controller", &SimulationResult::controller)
      .def_readonly("label", &SimulationResult::label)
      .def_property_readonly(
          "trace",
          [](py::object self) {
            const SimulationResult& r = self.cast<const SimulationResult&>();
            const Trace& t = r.trace;
            // A read-only view on the C++ buffer, kept alive by this result.
            py::array_t<Scalar> a({static_cast<py::ssize_t>(t.rows_written), py::ssize_t{kTraceChannelCount}},
                                  {py::ssize_t{sizeof(Scalar) * kTraceChannelCount}, py::ssize_t{sizeof(Scalar)}},
                                  t.data.data(), self);
            py::detail::array_proxy(a.ptr())->flags &= ~py::detail::npy_api::NPY_ARRAY_WRITEABLE_;
            return a;
          },
          "samples × TRACE_CHANNELS, one row per controller sample (fewer rows if the run diverged).")
      .def_property_readonly("diverged", [](const SimulationResult& r) { return r.trace.diverged; })
      .def_property_readonly("diverged_at_s", [](const SimulationResult& r) { return r.trace.diverged_at_s; })
      .def_property_readonly("funnel_clips", [](const SimulationResult& r) { return r.trace.funnel_clips; },
                             "Samples at which the barrier transformation held |e/ρ| at its clip.");

  m.def(
      "simulate",
      [](const py::object& config, const std::string& controller) {
        const CaseConfig& c = config_of(config);
        const ControllerSpec* spec = c.find(controller);
        if (!spec) throw py::key_error("no controller '" + controller + "' in " + c.source);
        auto result = std::make_unique<SimulationResult>();
        result->controller = spec->key;
        result->label = spec->label;
        {
          py::gil_scoped_release release;
          run_scenario(c, *spec, result->trace);
        }
        return result;
      },
      py::arg("config"), py::arg("controller"),
      "Runs the scenario's controller `controller` (a key such as 'C1') over the whole simulation, in C++ with "
      "the GIL released.");
}

}  // namespace ehservo::python
