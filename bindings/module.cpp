#include "bind.hpp"

PYBIND11_MODULE(_core, m) {
  m.doc() =
      "ehservo's C++ core: the configuration loaders, the cylinder plant, the controllers, the fixed-step simulator "
      "and the CANopen node. Use it through the ehservo package.";
  m.attr("__version__") = EHSERVO_VERSION;
  m.attr("SCHEMA_VERSION") = ehservo::kScenarioSchemaVersion;
  m.attr("RIG_SCHEMA_VERSION") = ehservo::kRigSchemaVersion;
  ehservo::python::bind_config(m);
  ehservo::python::bind_sim(m);
  ehservo::python::bind_plant(m);
  ehservo::python::bind_controllers(m);
  ehservo::python::bind_can(m);
}
