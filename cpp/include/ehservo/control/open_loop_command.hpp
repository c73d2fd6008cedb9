// A constant valve command: for open-loop checks of the plant (a held
// cylinder, a valve step), through the same simulator as the controllers.
#pragma once

#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/reference_trajectory.hpp"

namespace ehservo {

class OpenLoopCommand {
 public:
  explicit OpenLoopCommand(Scalar command) noexcept : u_(command) {}
  void reset() noexcept { diag_ = ControllerDiagnostics{}; }
  Scalar update(Scalar /*t*/, const Reference& r, const Measurement& y) noexcept {
    diag_.e = y.position_m - r.x;
    return u_;
  }
  const ControllerDiagnostics& diagnostics() const noexcept { return diag_; }

 private:
  Scalar u_;
  ControllerDiagnostics diag_;
};

}  // namespace ehservo
