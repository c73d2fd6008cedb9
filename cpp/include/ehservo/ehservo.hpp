// Everything of the real-time library at once. Each header also compiles on
// its own. config.hpp and scenario.hpp (setup only) also need toml++: link
// ehservo::config for them.
#pragma once

#include "ehservo/adaptive_robust_law.hpp"
#include "ehservo/arc_eso_nn.hpp"
#include "ehservo/asymmetric_cylinder.hpp"
#include "ehservo/controller_diagnostics.hpp"
#include "ehservo/cylinder_model.hpp"
#include "ehservo/cylinder_params.hpp"
#include "ehservo/discontinuous_projection.hpp"
#include "ehservo/disturbance.hpp"
#include "ehservo/error_transformation.hpp"
#include "ehservo/extended_state_observer.hpp"
#include "ehservo/first_order_filter.hpp"
#include "ehservo/open_loop_command.hpp"
#include "ehservo/performance_function.hpp"
#include "ehservo/pid.hpp"
#include "ehservo/position_sensor.hpp"
#include "ehservo/ppnarc.hpp"
#include "ehservo/reference_trajectory.hpp"
#include "ehservo/simulator.hpp"
#include "ehservo/slnn.hpp"
#include "ehservo/turning_phasor.hpp"
#include "ehservo/types.hpp"
