// A single-producer single-consumer ring of fixed capacity: the real-time
// loop pushes, another thread pops. Both sides are wait-free: push() never
// blocks and never allocates (a full ring refuses the item, and the producer
// counts it), so memory stays what setup allocated however long the run.
#pragma once

#include <atomic>
#include <cstddef>
#include <memory>

namespace ehservo {

template <class T>
class SpscRing {
 public:
  // Setup: allocates room for `capacity` items (rounded up to a power of two).
  explicit SpscRing(std::size_t capacity) : mask_(round_up(capacity) - 1), items_(new T[mask_ + 1]) {}

  // Producer: false, and nothing stored, when the ring is full.
  bool push(const T& item) noexcept {
    const std::size_t head = head_.load(std::memory_order_relaxed);
    if (head - tail_.load(std::memory_order_acquire) > mask_) return false;
    items_[head & mask_] = item;
    head_.store(head + 1, std::memory_order_release);
    return true;
  }

  // Consumer: false when empty.
  bool pop(T& item) noexcept {
    const std::size_t tail = tail_.load(std::memory_order_relaxed);
    if (tail == head_.load(std::memory_order_acquire)) return false;
    item = items_[tail & mask_];
    tail_.store(tail + 1, std::memory_order_release);
    return true;
  }

  std::size_t capacity() const noexcept { return mask_ + 1; }

 private:
  static std::size_t round_up(std::size_t n) noexcept {
    std::size_t p = 1;
    while (p < n) p <<= 1;
    return p;
  }

  std::size_t mask_;
  std::unique_ptr<T[]> items_;
  alignas(64) std::atomic<std::size_t> head_{0};  // apart: the two sides do not share a cache line
  alignas(64) std::atomic<std::size_t> tail_{0};
};

}  // namespace ehservo
