// Position sensor with seeded white noise (Case 3). The generator is
// xoshiro256** seeded through splitmix64 and the Gaussian is Box-Muller, all
// written out here, so the same seed gives the same noise on any standard
// library (std::normal_distribution is implementation-defined).
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/plant/cylinder_params.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

class Xoshiro256 {
 public:
  explicit Xoshiro256(std::uint64_t seed) noexcept {
    for (auto& s : s_) {  // splitmix64
      seed += 0x9e3779b97f4a7c15ULL;
      std::uint64_t z = seed;
      z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
      z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
      s = z ^ (z >> 31);
    }
  }

  std::uint64_t next() noexcept {
    const std::uint64_t result = rotl(s_[1] * 5, 7) * 9;
    const std::uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = rotl(s_[3], 45);
    return result;
  }

  // Uniform in (0, 1]: never 0, so log() in Box-Muller is finite.
  Scalar uniform() noexcept { return (static_cast<Scalar>(next() >> 11) + 1.0) * 0x1.0p-53; }

  Scalar gaussian() noexcept {
    if (has_spare_) {
      has_spare_ = false;
      return spare_;
    }
    const Scalar r = std::sqrt(-2.0 * std::log(uniform())), a = 2 * kPi * uniform();
    spare_ = r * std::sin(a);
    has_spare_ = true;
    return r * std::cos(a);
  }

 private:
  static std::uint64_t rotl(std::uint64_t x, int k) noexcept { return (x << k) | (x >> (64 - k)); }
  std::uint64_t s_[4];
  Scalar spare_ = 0;
  bool has_spare_ = false;
};

// Band-limited white noise as Simulink's block makes it: a Gaussian sample
// of variance power/sample_time, held for sample_time.
class PositionSensor {
 public:
  explicit PositionSensor(const SensorNoiseOptions& o) noexcept
      : o_(o), rng_(o.seed), sigma_(std::sqrt(o.power_m2_s / o.sample_time_s)) {}

  Scalar measure(Scalar true_position, Scalar t) noexcept {
    if (!o_.enabled) return true_position;
    const auto slot = static_cast<std::int64_t>(std::floor(t / o_.sample_time_s + 1e-9));
    while (slot_ < slot) {
      held_ = sigma_ * rng_.gaussian();
      ++slot_;
    }
    return true_position + held_;
  }

 private:
  SensorNoiseOptions o_;
  Xoshiro256 rng_;
  Scalar sigma_;
  std::int64_t slot_ = -1;
  Scalar held_ = 0;
};

}  // namespace ehservo
