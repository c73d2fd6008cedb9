find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

pybind11_add_module(_core MODULE
  module.cpp
  bind_config.cpp
  bind_plant.cpp
  bind_controllers.cpp
  bind_sim.cpp
  bind_can.cpp)
target_link_libraries(_core PRIVATE ehservo::config)
install(TARGETS _core DESTINATION ehservo)
# The shipped scenarios travel with the package (ehservo.case_path finds them).
install(DIRECTORY ${PROJECT_SOURCE_DIR}/firmware_config/ DESTINATION ehservo/firmware_config)
