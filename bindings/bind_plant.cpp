#include "bind.hpp"
#include "ehservo/sim/scenario.hpp"

namespace ehservo::python {

Reference reference_from(const Vector4& r) { return Reference{r[0], r[1], r[2], r[3]}; }
Measurement measurement_from(const Vector4& y) { return Measurement{y[0], y[1], y[2], y[3]}; }

void bind_plant(py::module_& m) {
  py::class_<AsymmetricCylinder>(m, "AsymmetricCylinder",
                                 "The simulated valve-controlled asymmetric cylinder of a scenario, eqs. (1)-(3).\n"
                                 "State: [x_m, v_m_s, p1_pa, p2_pa, spool, spool_rate].")
      .def(py::init([](const py::object& config) { return make_plant(config_of(config)); }), py::arg("config"))
      .def(
          "derivative",
          [](const AsymmetricCylinder& p, const PlantVector& state, Scalar u, Scalar t) {
            PlantState s;
            s.q = state;
            return PlantVector(p.derivative(s, u, t));
          },
          py::arg("state"), py::arg("u"), py::arg("t_s"), "ṡ = f(s, u, t).")
      .def(
          "step",
          [](const AsymmetricCylinder& p, const PlantVector& state, Scalar u, Scalar t, Scalar h, int substeps) {
            if (substeps < 1) throw py::value_error("substeps must be >= 1, got " + std::to_string(substeps));
            if (!(h > 0)) throw py::value_error("h_s must be > 0");
            PlantState s;
            s.q = state;
            DisturbanceGrid d(p.disturbances(), h / substeps);
            for (int i = 0; i < substeps; ++i) p.step_rk4(s, u, h / substeps, d.step(t + i * h / substeps));
            return PlantVector(s.q);
          },
          py::arg("state"), py::arg("u"), py::arg("t_s"), py::arg("h_s"), py::arg("substeps") = 1,
          "Advances the state by h_s with u held, in `substeps` RK4 steps; returns the new state.")
      .def(
          "flows",
          [](const AsymmetricCylinder& p, const PlantVector& state, Scalar u) {
            PlantState s;
            s.q = state;
            const ChamberFlows f = p.flows(s, u);
            return py::make_tuple(f.q1, f.q2);
          },
          py::arg("state"), py::arg("u"), "(q1, q2) of eq. (2), m³/s.")
      .def_property_readonly("theta", [](const AsymmetricCylinder& p) { return ParameterVector(p.params().theta()); },
                             "θ = [b/m, βe/m, βe·Ci/m, βe·kq/m] of these physics.");
}

}  // namespace ehservo::python
