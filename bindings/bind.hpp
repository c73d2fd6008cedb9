// Declarations shared by the binding files: one function per concept, called
// from module.cpp (Pinocchio's expose-*.cpp). Bindings add docstrings and
// conversions only; no behaviour lives here.
#pragma once

#include <pybind11/eigen.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include "ehservo/config.hpp"

namespace ehservo::python {

namespace py = pybind11;

void bind_plant(py::module_& m);
void bind_controllers(py::module_& m);
void bind_sim(py::module_& m);

// A loaded scenario, or ConfigError with every issue.
const CaseConfig& config_of(const py::object& config);

Reference reference_from(const Vector4& r);
Measurement measurement_from(const Vector4& y);

}  // namespace ehservo::python
