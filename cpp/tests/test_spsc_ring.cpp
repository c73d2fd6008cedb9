// rt/spsc_ring.hpp: the telemetry's ring. A full ring refuses instead of
// waiting or growing; items come out in order, across two threads.
#include "ehservo/rt/spsc_ring.hpp"

#include <doctest/doctest.h>

#include <thread>

using ehservo::SpscRing;

TEST_CASE("SpscRing: a power-of-two capacity, FIFO order, a full ring refuses") {
  SpscRing<int> ring(5);
  CHECK(ring.capacity() == 8);
  for (int i = 0; i < 8; ++i) CHECK(ring.push(i));
  CHECK_FALSE(ring.push(8));  // full: refused, nothing overwritten
  int x = -1;
  for (int i = 0; i < 8; ++i) {
    REQUIRE(ring.pop(x));
    CHECK(x == i);
  }
  CHECK_FALSE(ring.pop(x));
  CHECK(ring.push(9));  // room again, wrapping around
  REQUIRE(ring.pop(x));
  CHECK(x == 9);
}

TEST_CASE("SpscRing: one producer and one consumer thread see every item once, in order") {
  SpscRing<long> ring(64);
  constexpr long kItems = 200000;
  long refused = 0;
  std::thread producer([&] {
    for (long i = 0; i < kItems; ++i)
      while (!ring.push(i)) ++refused;  // the test waits; the real-time loop would count and go on
  });
  long expected = 0, x = 0;
  while (expected < kItems)
    if (ring.pop(x)) CHECK(x == expected++);
  producer.join();
  CHECK_FALSE(ring.pop(x));
}
