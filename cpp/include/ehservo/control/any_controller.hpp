// The closed set of controllers as one type: what a scenario or a rig file
// can name, and the excitation plan of a commissioning run. It has the interface every controller has (reset, update,
// diagnostics, period_s), so the CAN node and the real-time loop take it
// like any concrete controller. The simulator instead visits it once per run
// (visit()), so each closed loop is a concrete, inlined one.
#pragma once

#include <type_traits>
#include <utility>
#include <variant>

#include "ehservo/control/arc_eso_nn.hpp"
#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/excitation_command.hpp"
#include "ehservo/control/pid.hpp"
#include "ehservo/control/ppnarc.hpp"
#include "ehservo/control/reference_trajectory.hpp"

namespace ehservo {

class AnyController {
 public:
  using Variant = std::variant<Ppnarc, ArcEsoNn, Pid, ExcitationCommand>;

  template <class C, class = std::enable_if_t<std::is_constructible_v<Variant, C&&>>>
  AnyController(C&& controller) noexcept : v_(std::forward<C>(controller)) {}  // NOLINT: implicit on purpose

  // The held controller if it is a C, else null.
  template <class C>
  C* get_if() noexcept {
    return std::get_if<C>(&v_);
  }
  template <class C>
  const C* get_if() const noexcept {
    return std::get_if<C>(&v_);
  }

  // f(concrete controller&): the held controller as its own type.
  template <class F>
  decltype(auto) visit(F&& f) noexcept {
    return std::visit(std::forward<F>(f), v_);
  }
  template <class F>
  decltype(auto) visit(F&& f) const noexcept {
    return std::visit(std::forward<F>(f), v_);
  }

  // Each call dispatches on the held type; none allocates or throws.
  void reset() noexcept {
    visit([](auto& c) { c.reset(); });
  }
  Scalar update(Scalar t, const Reference& r, const Measurement& y) noexcept {
    return visit([&](auto& c) { return c.update(t, r, y); });
  }
  const ControllerDiagnostics& diagnostics() const noexcept {
    return visit([](const auto& c) -> const ControllerDiagnostics& { return c.diagnostics(); });
  }
  Scalar period_s() const noexcept {
    return visit([](const auto& c) { return c.period_s(); });
  }

 private:
  Variant v_;
};

}  // namespace ehservo
