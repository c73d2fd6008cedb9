// slnn.hpp: the single-hidden-layer networks of (16)-(21), one node per
// normalised input.
#include "ehservo/control/slnn.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using ehservo::ModifiedSigmoid;
using ehservo::NetworkInputBound;
using ehservo::SingleHiddenLayerNetwork;
using ehservo_test::rel;

namespace {

constexpr double kLimit = 10.0;  // case1.toml's weight_limit_w1, far from the weights used here

ModifiedSigmoid sigmoid(double a, double b, double c) {
  ModifiedSigmoid h;
  h.gain_a = a;
  h.slope_b = b;
  h.offset_c = c;
  return h;
}

NetworkInputBound case1_bound() {
  NetworkInputBound B;
  B << 1.0, 0.02, 0.0628319, 0.197392, 1.0, 0.0036, 0.18;
  return B;
}

}  // namespace

TEST_CASE("modified sigmoid: h(s) = a/(1 + exp(-b s)) + c, the default is tanh(s/2)") {
  const ModifiedSigmoid def;
  for (double s : {-30.0, -2.0, -0.5, 0.0, 0.3, 1.0, 4.0, 30.0}) {
    CAPTURE(s);
    CHECK(def(s) == doctest::Approx(std::tanh(s / 2)).epsilon(1e-14).scale(1e-14));
    const ModifiedSigmoid h = sigmoid(3.0, 0.7, -1.2);
    CHECK(h(s) == rel(3.0 / (1 + std::exp(-0.7 * s)) - 1.2, 1e-15));
  }
  const ModifiedSigmoid h = sigmoid(3.0, 0.7, -1.2);
  CHECK(h(0) == rel(0.3, 1e-12));      // a/2 + c
  CHECK(h(1e3) == rel(1.8, 1e-12));    // a + c
  CHECK(h(-1e3) == rel(-1.2, 1e-12));  // c
}

TEST_CASE("SLNN: hidden() applies h(X_j / B_j) node by node, with the first N bounds") {
  const ModifiedSigmoid h = sigmoid(3.0, 0.7, -1.2);
  const NetworkInputBound B = case1_bound();
  SingleHiddenLayerNetwork<6>::Vector X1;
  X1 << 1.0, 0.015, -0.04, 0.1, 0.6, -0.002;
  const SingleHiddenLayerNetwork<6> nn1(h, B, SingleHiddenLayerNetwork<6>::Vector::Constant(14.0),
                                        SingleHiddenLayerNetwork<6>::Vector::Constant(0.05), kLimit);
  const auto out1 = nn1.hidden(X1);
  for (int j = 0; j < 6; ++j) {
    CAPTURE(j);
    CHECK(out1[j] == rel(3.0 / (1 + std::exp(-0.7 * X1[j] / B[j])) - 1.2, 1e-14));
  }
  // Node j sees input j only.
  for (int i = 0; i < 6; ++i) {
    auto X = X1;
    X[i] += 0.5 * B[i];
    const auto out = nn1.hidden(X);
    for (int j = 0; j < 6; ++j) {
      CAPTURE(i);
      CAPTURE(j);
      if (j == i)
        CHECK(out[j] > out1[j]);  // h is increasing for a·b > 0
      else
        CHECK(out[j] == out1[j]);
    }
  }

  // N = 7 uses all seven bounds, z3's included.
  SingleHiddenLayerNetwork<7>::Vector X2;
  X2 << X1, 0.09;
  const SingleHiddenLayerNetwork<7> nn2(h, B, SingleHiddenLayerNetwork<7>::Vector::Constant(10.0),
                                        SingleHiddenLayerNetwork<7>::Vector::Constant(0.05), kLimit);
  const auto out2 = nn2.hidden(X2);
  CHECK(out2.head<6>() == out1);
  CHECK(out2[6] == rel(3.0 / (1 + std::exp(-0.7 * 0.09 / 0.18)) - 1.2, 1e-14));
  // X2 = [X1; z3]: extending h(X1) by the z3 node is h(X2), to the bit.
  CHECK(nn2.hidden_extending(out1, 0.09) == out2);
}

TEST_CASE("SLNN: output() is W_hat' h (19), starting from the initial weights") {
  SingleHiddenLayerNetwork<6>::Vector w0;
  w0 << 0.1, -0.2, 0.3, 0.05, -0.5, 2.0;
  const SingleHiddenLayerNetwork<6> nn(ModifiedSigmoid{}, case1_bound(),
                                       SingleHiddenLayerNetwork<6>::Vector::Constant(14.0), w0, kLimit);
  CHECK(nn.weights() == w0);
  SingleHiddenLayerNetwork<6>::Vector hv;
  hv << 0.5, -0.25, 0.125, 0.9, -0.7, 0.01;
  const double expected = 0.1 * 0.5 + 0.2 * 0.25 + 0.3 * 0.125 + 0.05 * 0.9 + 0.5 * 0.7 + 2.0 * 0.01;
  CHECK(nn.output(hv) == rel(expected, 1e-15));
}

TEST_CASE("SLNN: adapt() adds step h rate z / B_last (20), (21), and reset() restores the weights") {
  const NetworkInputBound B = case1_bound();
  SingleHiddenLayerNetwork<6>::Vector rate1, w01, h1;
  rate1 << 14, 13, 12, 11, 10, 9;
  w01 << 0.05, 0.04, 0.03, 0.02, 0.01, 0.0;
  h1 << 0.5, -0.3, 0.2, 0.1, -0.9, 0.6;
  SingleHiddenLayerNetwork<6> nn1(ModifiedSigmoid{}, B, rate1, w01, kLimit);
  const double z2 = 0.0012, step = 1e-4;
  nn1.adapt(h1, z2, step);
  for (int j = 0; j < 6; ++j) {
    CAPTURE(j);
    // N = 6 adapts on z2, normalised by z2's bound B[5].
    CHECK(nn1.weights()[j] == rel(w01[j] + step * rate1[j] * h1[j] * z2 / B[5], 1e-13));
  }
  nn1.adapt(h1, -z2, step);  // the opposite error undoes it
  for (int j = 0; j < 6; ++j) CHECK_NEAR(nn1.weights()[j], w01[j], 1e-17);
  nn1.adapt(h1, z2, step);
  nn1.reset();
  CHECK(nn1.weights() == w01);

  SingleHiddenLayerNetwork<7>::Vector rate2 = SingleHiddenLayerNetwork<7>::Vector::Constant(10.0), w02, h2;
  w02.setConstant(0.05);
  h2 << 0.5, -0.3, 0.2, 0.1, -0.9, 0.6, -0.4;
  SingleHiddenLayerNetwork<7> nn2(ModifiedSigmoid{}, B, rate2, w02, kLimit);
  const double z3 = -0.05;
  nn2.adapt(h2, z3, step);
  for (int j = 0; j < 7; ++j) {
    CAPTURE(j);
    // N = 7 adapts on z3, normalised by B[6]; the sign follows +Γ·h·z.
    CHECK(nn2.weights()[j] == rel(0.05 + step * 10.0 * h2[j] * z3 / B[6], 1e-13));
  }
  CHECK(nn2.weights()[0] < 0.05);  // h > 0, z < 0: the weight falls
}

TEST_CASE("modified sigmoid: slope() is dh/ds (central difference)") {
  for (const ModifiedSigmoid& h : {ModifiedSigmoid{}, sigmoid(3.0, 0.7, -1.2), sigmoid(1.0, 4.0, 0.0)}) {
    for (double s : {-6.0, -1.0, -0.2, 0.0, 0.4, 2.0, 7.0}) {
      CAPTURE(s);
      const double d = 1e-5;
      // Relative, plus the rounding of h (~1e-16) over the step.
      CHECK_NEAR(h.slope(s), (h(s + d) - h(s - d)) / (2 * d), 1e-8 * h.slope(s) + 1e-10);
      CHECK(h.slope(s) > 0);  // a·b > 0: increasing
    }
    CHECK(h.slope(0) == rel(h.gain_a * h.slope_b / 4, 1e-15));
  }
  // tanh(s/2) has slope (1 − tanh²(s/2))/2.
  const double t = std::tanh(0.3);
  CHECK(ModifiedSigmoid{}.slope(0.6) == rel((1 - t * t) / 2, 1e-14));
}

TEST_CASE("SLNN: hidden_slope() is d hidden_j / d X_j, with the 1/B_j of the normalisation") {
  const NetworkInputBound B = case1_bound();
  const SingleHiddenLayerNetwork<7> nn(sigmoid(3.0, 0.7, -1.2), B, SingleHiddenLayerNetwork<7>::Vector::Ones(),
                                       SingleHiddenLayerNetwork<7>::Vector::Zero(), kLimit);
  SingleHiddenLayerNetwork<7>::Vector X;
  X << 1.0, 0.015, -0.04, 0.1, 0.6, -0.002, 0.09;
  const auto slope = nn.hidden_slope(X);
  for (int j = 0; j < 7; ++j) {
    CAPTURE(j);
    const double d = 1e-6 * B[j];
    auto Xp = X, Xm = X;
    Xp[j] += d;
    Xm[j] -= d;
    CHECK(slope[j] == rel((nn.hidden(Xp)[j] - nn.hidden(Xm)[j]) / (2 * d), 1e-7));
  }
  // The chain rule d/dt h(X(t)) = hidden_slope ⊙ Ẋ, checked along a line.
  SingleHiddenLayerNetwork<7>::Vector Xdot;
  Xdot << 0.0, 0.06, 0.19, -0.6, 2.0, 0.01, -0.3;
  const double dt = 1e-7;
  const SingleHiddenLayerNetwork<7>::Vector fd = (nn.hidden(X + dt * Xdot) - nn.hidden(X - dt * Xdot)) / (2 * dt);
  const SingleHiddenLayerNetwork<7>::Vector chain = slope.cwiseProduct(Xdot);
  for (int j = 0; j < 7; ++j) CHECK_NEAR(chain[j], fd[j], 1e-6 * (std::abs(fd[j]) + 1e-3));
}

TEST_CASE("SLNN: weight_rate() is W_hat_dot of (20) without applying it, and adapt() applies one Euler step of it") {
  const NetworkInputBound B = case1_bound();
  SingleHiddenLayerNetwork<6>::Vector rate, w0, h;
  rate << 14, 13, 12, 11, 10, 9;
  w0 << 0.05, 0.04, 0.03, 0.02, 0.01, 0.0;
  h << 0.5, -0.3, 0.2, 0.1, -0.9, 0.6;
  SingleHiddenLayerNetwork<6> nn(ModifiedSigmoid{}, B, rate, w0, kLimit);
  const auto r = nn.weight_rate(h, 0.0012);
  CHECK(nn.weights() == w0);  // not applied
  for (int j = 0; j < 6; ++j) CHECK(r[j] == rel(rate[j] * h[j] * 0.0012 / B[5], 1e-13));
  nn.adapt(h, 0.0012, 1e-4);
  for (int j = 0; j < 6; ++j) CHECK(nn.weights()[j] == rel(w0[j] + 1e-4 * r[j], 1e-14));
}

TEST_CASE("SLNN: every weight is kept in [-limit, limit], from the initial weights on") {
  const NetworkInputBound B = case1_bound();
  SingleHiddenLayerNetwork<6>::Vector w0, h;
  w0 << 0.5, -3.0, 2.0, 0.0, 1.9, -1.9;
  h << 1.0, 1.0, -1.0, 0.5, 0.0005, -0.0005;
  const double limit = 2.0;
  SingleHiddenLayerNetwork<6> nn(ModifiedSigmoid{}, B, SingleHiddenLayerNetwork<6>::Vector::Constant(100.0), w0,
                                 limit);
  // Initial weights outside the box are projected onto it.
  SingleHiddenLayerNetwork<6>::Vector expected0;
  expected0 << 0.5, -2.0, 2.0, 0.0, 1.9, -1.9;
  CHECK(nn.weights() == expected0);
  // One step of 100·h_j (z/B_last = 1, step 1 s): the weights it carries past
  // ±limit stop there, the others take the plain Euler step of (20).
  nn.adapt(h, 0.0036, 1.0);
  const SingleHiddenLayerNetwork<6>::Vector w = nn.weights();
  CHECK(w[0] == limit);
  CHECK(w[1] == limit);   // from −limit across the whole box, capped at +limit
  CHECK(w[2] == -limit);
  CHECK(w[3] == limit);
  CHECK(w[4] == rel(1.9 + 100.0 * 0.0005, 1e-12));
  CHECK(w[5] == rel(-1.9 - 100.0 * 0.0005, 1e-12));
  nn.reset();
  CHECK(nn.weights() == expected0);
}
