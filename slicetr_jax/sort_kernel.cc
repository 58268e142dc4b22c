// The slicer's sort on the CPU: an XLA FFI custom call that sorts uint32 keys along the last
// axis and finds where given bounds fall in the sorted keys (searchsorted, side "left");
// slicetr_jax/sort_kernel.py registers it, docs/slicing.md has the figures.
//
// Why not a comparison sort: the slicer's keys pack (azimuth cell, row) as
// cell << index_bits | row, with index_bits = bit_length(N - 1), and dropped rows all ones.
// Rows of one cell are then already in ascending order in the input, so a stable counting sort
// on the cell bits alone (one or two O(N) passes) gives exactly the ascending order. A row that
// breaks that pattern sends its frame to std::sort instead: the result is always the sorted
// keys, whatever the input.

#include <algorithm>
#include <cstdint>
#include <system_error>
#include <thread>
#include <vector>

#ifdef __linux__
#include <sched.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

int BitLength(uint64_t x) { return x ? 64 - __builtin_clzll(x) : 0; }

// The cores this process may run on: its affinity mask (taskset, a cluster's cpuset) where
// the OS has one, not every core of the machine.
int64_t Cores() {
#ifdef __linux__
  cpu_set_t set;
  if (sched_getaffinity(0, sizeof(set), &set) == 0) return std::max(1, CPU_COUNT(&set));
#endif
  return std::max(1u, std::thread::hardware_concurrency());
}

// One stable counting-sort pass of in[0, n) by bits [shift, shift + bits) into out; bits <= 16.
void CountingPass(const uint32_t* in, uint32_t* out, int64_t n, int shift, int bits,
                  std::vector<uint32_t>& count) {
  const uint32_t mask = (uint32_t{1} << bits) - 1;
  count.assign(size_t{1} << bits, 0);
  for (int64_t i = 0; i < n; ++i) ++count[(in[i] >> shift) & mask];
  uint32_t start = 0;
  for (uint32_t& c : count) {
    const uint32_t size = c;
    c = start;
    start += size;
  }
  for (int64_t i = 0; i < n; ++i) out[count[(in[i] >> shift) & mask]++] = in[i];
}

// True when every key is all ones or holds its own position in its low index_bits bits.
bool HoldsPositions(const uint32_t* keys, int64_t n, int index_bits) {
  const uint32_t mask = (uint32_t{1} << index_bits) - 1;
  bool ok = true;
  for (int64_t i = 0; i < n; ++i) {
    ok &= (keys[i] == UINT32_MAX) | ((keys[i] & mask) == static_cast<uint32_t>(i));
  }
  return ok;
}

void SortRow(const uint32_t* in, uint32_t* out, int64_t n) {
  const int index_bits = std::max(1, BitLength(static_cast<uint64_t>(n - 1)));
  if (n < 2 || index_bits >= 32 || !HoldsPositions(in, n, index_bits)) {
    std::copy(in, in + n, out);
    std::sort(out, out + n);
    return;
  }
  std::vector<uint32_t> count;
  const int high = 32 - index_bits;  // the bits to sort by
  if (high <= 16) {
    CountingPass(in, out, n, index_bits, high, count);
    return;
  }
  // Short frames leave more than 16 cell bits: two stable passes (LSD), lower digit first.
  std::vector<uint32_t> tmp(n);
  const int low = high / 2;
  CountingPass(in, tmp.data(), n, index_bits, low, count);
  CountingPass(tmp.data(), out, n, index_bits + low, high - low, count);
}

// Sorts row r of keys into sorted and, for each bound b of bounds' row r, writes where it
// would go in the sorted row (the first position whose key is not below b).
void SortAndSearchRow(const uint32_t* in, uint32_t* out, int64_t n, const uint32_t* bounds,
                      int32_t* positions, int64_t m) {
  SortRow(in, out, n);
  for (int64_t j = 0; j < m; ++j) {
    positions[j] = static_cast<int32_t>(std::lower_bound(out, out + n, bounds[j]) - out);
  }
}

ffi::Error SortAndSearchImpl(ffi::Buffer<ffi::U32> keys, ffi::Buffer<ffi::U32> bounds,
                             ffi::ResultBuffer<ffi::U32> sorted,
                             ffi::ResultBuffer<ffi::S32> positions) {
  const auto dims = keys.dimensions();
  const auto bound_dims = bounds.dimensions();
  if (dims.size() == 0 || bound_dims.size() != dims.size() ||
      !std::equal(dims.begin(), dims.end() - 1, bound_dims.begin())) {
    return ffi::Error::InvalidArgument(
        "slicetr_sort_u32: keys (..., N) and bounds (..., M) must share their leading axes");
  }
  const int64_t n = dims.back(), m = bound_dims.back();
  int64_t rows = 1;
  for (size_t d = 0; d + 1 < dims.size(); ++d) rows *= dims[d];
  const uint32_t* in = keys.typed_data();
  const uint32_t* bound = bounds.typed_data();
  uint32_t* out = sorted->typed_data();
  int32_t* pos = positions->typed_data();
  auto row = [=](int64_t r) {
    SortAndSearchRow(in + r * n, out + r * n, n, bound + r * m, pos + r * m, m);
  };
  // Frames are independent: a batch is split over the cores (XLA runs a custom call on one
  // thread, and nothing else of the slicer can run before the sort is done).
  const int64_t workers = rows * n < (int64_t{1} << 16) ? 1 : std::min<int64_t>(rows, Cores());
  std::vector<std::thread> threads;
  for (int64_t w = 1; w < workers; ++w) {
    try {
      threads.emplace_back([=] {
        for (int64_t r = w; r < rows; r += workers) row(r);
      });
    } catch (const std::system_error&) {  // no thread to be had: the rest on this one
      break;
    }
  }
  // Rows r with r % workers in [1, started] are the threads'; this thread takes the others.
  const int64_t started = static_cast<int64_t>(threads.size());
  for (int64_t r = 0; r < rows; ++r) {
    if (r % workers == 0 || r % workers > started) row(r);
  }
  for (std::thread& t : threads) t.join();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(SlicetrSortU32, SortAndSearchImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Ret<ffi::Buffer<ffi::U32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
