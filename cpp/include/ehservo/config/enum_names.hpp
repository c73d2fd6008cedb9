// The text form of every enumeration a configuration file names (its TOML
// strings), for the reader and for the bindings' printed form.
#pragma once

#include <string>
#include <utility>

#include "ehservo/can/can_map.hpp"
#include "ehservo/control/error_transformation.hpp"
#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/sim/scenario.hpp"

namespace ehservo {

namespace detail {

template <class E>
struct EnumNames;

template <>
struct EnumNames<TrajectoryKind> {
  static constexpr std::pair<const char*, TrajectoryKind> values[] = {{"cosine", TrajectoryKind::kCosine},
                                                                      {"ramped_sine", TrajectoryKind::kRampedSine}};
};
template <>
struct EnumNames<ErrorTransformationKind> {
  static constexpr std::pair<const char*, ErrorTransformationKind> values[] = {
      {"linear", ErrorTransformationKind::kLinear}, {"barrier", ErrorTransformationKind::kBarrier}};
};
template <>
struct EnumNames<SignalEncoding> {
  static constexpr std::pair<const char*, SignalEncoding> values[] = {
      {"int16", SignalEncoding::kInt16}, {"int32", SignalEncoding::kInt32}, {"real32", SignalEncoding::kReal32}};
};
template <>
struct EnumNames<CommunicationErrorBehaviour> {
  static constexpr std::pair<const char*, CommunicationErrorBehaviour> values[] = {
      {"pre-operational", CommunicationErrorBehaviour::kPreOperational},
      {"no-change", CommunicationErrorBehaviour::kNoChange},
      {"stopped", CommunicationErrorBehaviour::kStopped}};
};
template <>
struct EnumNames<ControllerKind> {
  static constexpr std::pair<const char*, ControllerKind> values[] = {
      {"ppnarc", ControllerKind::kPpnarc}, {"arc_eso_nn", ControllerKind::kArcEsoNn}, {"pid", ControllerKind::kPid}};
};

template <class E>
std::string enum_choices() {
  std::string s;
  for (const auto& [name, value] : EnumNames<E>::values) s += (s.empty() ? "\"" : ", \"") + std::string(name) + "\"";
  return s;
}

template <class E>
const char* enum_name(E e) {
  for (const auto& [name, value] : EnumNames<E>::values)
    if (value == e) return name;
  return "?";
}

}  // namespace detail

}  // namespace ehservo
