// Declarations shared by the binding files: one function per concept, called
// from module.cpp (Pinocchio's expose-*.cpp). Bindings add docstrings and
// conversions only; no behaviour lives here.
#pragma once

#include <pybind11/eigen.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include "ehservo/config/excitation_file.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo/config/scenario_file.hpp"

namespace ehservo::python {

namespace py = pybind11;

void bind_config(py::module_& m);
void bind_plant(py::module_& m);
void bind_controllers(py::module_& m);
void bind_sim(py::module_& m);
void bind_can(py::module_& m);

// Raises ehservo._core.ConfigError carrying every issue as (file, key, message).
[[noreturn]] void raise_config_error(const std::vector<ConfigIssue>& issues);

// A loaded scenario, or ConfigError with every issue.
const CaseConfig& config_of(const py::object& config);

// The same field list as the loader (visit), written into nested dicts.
struct DictWriter {
  py::dict out;

  template <class T>
  void operator()(const char* key, T& value) {
    if constexpr (std::is_enum_v<T>)
      out[key] = detail::enum_name(value);
    else
      out[key] = value;
  }
  template <class T>
  void optional(const char* key, T& value) {
    (*this)(key, value);
  }
  template <class S>
  void section(const char* key, S& value) {
    DictWriter sub;
    value.visit(sub);
    out[key] = sub.out;
  }
};

Reference reference_from(const Vector4& r);
Measurement measurement_from(const Vector4& y);

}  // namespace ehservo::python
