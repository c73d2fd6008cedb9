#include "bind.hpp"
#include "ehservo/sim/scenario.hpp"

namespace ehservo::python {
namespace {

py::dict diagnostics_dict(const ControllerDiagnostics& d) {
  py::dict out;
  out["e_m"] = d.e;
  out["rho_m"] = d.rho;
  out["z1"] = d.z1;
  out["z2"] = d.z2;
  out["z3"] = d.z3;
  out["u_a"] = d.u_a;
  out["u_s"] = d.u_s;
  out["ks2"] = d.ks2;
  out["ks3"] = d.ks3;
  out["nn1_m_s2"] = d.nn1;
  out["nn2_m_s3"] = d.nn2;
  out["eso_x4_m_s3"] = d.disturbance;
  out["theta_hat"] = ParameterVector(d.theta_hat);
  out["funnel_clips"] = d.funnel_clips;
  return out;
}

template <class C>
void bind_controller(py::module_& m, const char* name, const char* doc) {
  py::class_<C>(m, name, doc)
      .def(
          "update",
          [](C& c, Scalar t, const Vector4& reference, const Vector4& measurement) {
            return c.update(t, reference_from(reference), measurement_from(measurement));
          },
          py::arg("t_s"), py::arg("reference"), py::arg("measurement"),
          "One control period. reference = [x1d_m, v_m_s, a_m_s2, jerk_m_s3], measurement = [x_m, v_m_s, p1_pa, "
          "p2_pa]. Returns u and advances the controller's states by one period.")
      .def("reset", &C::reset, "Back to the initial estimates and filter states.")
      .def_property_readonly(
          "diagnostics", [](const C& c) { return diagnostics_dict(c.diagnostics()); },
          "Internals after the last update (NaN where this controller has no such signal).")
      .def_property_readonly("period_s", &C::period_s);
}

}  // namespace

void bind_controllers(py::module_& m) {
  bind_controller<Ppnarc>(m, "Ppnarc", "PPNARC (C1) and its ablations PPARC, PPRC: Section 3 of the paper.");
  bind_controller<ArcEsoNn>(m, "ArcEsoNn", "ARC + fourth-order ESO + NN, Case 2's C2 (ref. [20]).");
  bind_controller<Pid>(m, "Pid", "Position PID with velocity feed-forward, anti-windup and output limit.");

  m.def(
      "make_controller",
      [](const py::object& config, const std::string& key, std::optional<Scalar> period_s) -> py::object {
        const CaseConfig& c = config_of(config);
        const ControllerSpec* spec = c.find(key);
        if (!spec) throw py::key_error("no controller '" + key + "' in " + c.source);
        const Scalar h = period_s.value_or(c.simulation.controller_period_s);
        if (!(h > 0)) throw py::value_error("period_s must be > 0");
        return make_controller(c, *spec, h).visit([](auto& ctrl) { return py::cast(std::move(ctrl)); });
      },
      py::arg("config"), py::arg("key"), py::arg("period_s") = py::none(),
      "The scenario's controller `key` as a stand-alone object, sampled at period_s (default: the scenario's).");
}

}  // namespace ehservo::python
