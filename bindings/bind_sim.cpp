#include <memory>

#include "bind.hpp"
#include "ehservo/sim/scenario.hpp"

namespace ehservo::python {
namespace {

struct SimulationResult {
  Trace trace;
  std::string controller;
  std::string label;
};

}  // namespace

void bind_sim(py::module_& m) {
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
