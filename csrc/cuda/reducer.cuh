// Deterministic reductions shared by the segment kernels.
//
// * Max with argument: candidates are (value, position) pairs, position = index into the
//   segment order (p in [ptr[s], ptr[s+1])), -1 = none. `arg_better` is a strict total order
//   (NaN above everything, then larger value, then smaller position), so the winner does not
//   depend on the order in which candidates are combined: the butterfly over lanes gives exactly
//   the sequential "first maximum in segment order, first NaN wins" of the contract.
// * Sums: each lane sums its rows in ascending position, then a fixed xor butterfly combines the
//   lanes; every lane ends with the same bits and the result is identical run to run.
#pragma once

#include "utils.cuh"

namespace eswn_ops {
namespace cuda {

// Is candidate (vb, pb) better than (va, pa)? P: int64_t positions, or int lane / row indices
// in the v2 kernels' shared-memory reductions.
template <typename T, typename P>
__device__ __forceinline__ bool arg_better(T vb, P pb, T va, P pa) {
  if (pb < 0) return false;
  if (pa < 0) return true;
  const bool na = is_nan(va);
  const bool nb = is_nan(vb);
  if (na || nb) {
    if (na && nb) return pb < pa;
    return nb;
  }
  if (vb > va) return true;
  if (vb < va) return false;
  return pb < pa;
}

// NaN-propagating max (value only).
template <typename T>
__device__ __forceinline__ T nan_max(T a, T b) {
  if (is_nan(a)) return a;
  if (is_nan(b)) return b;
  return b > a ? b : a;
}

// Combine across lanes that differ in the bits of [from, 32): xor offsets from, 2*from, ...
template <typename T>
__device__ __forceinline__ T butterfly_sum(T v, int from) {
  for (int o = from; o < kWarpSize; o <<= 1) v += __shfl_xor_sync(kFullMask, v, o);
  return v;
}

template <typename T>
__device__ __forceinline__ T butterfly_max(T v, int from) {
  for (int o = from; o < kWarpSize; o <<= 1) v = nan_max(v, __shfl_xor_sync(kFullMask, v, o));
  return v;
}

template <typename T>
__device__ __forceinline__ void butterfly_argmax(T& v, int64_t& p, int from) {
  for (int o = from; o < kWarpSize; o <<= 1) {
    const T ov = __shfl_xor_sync(kFullMask, v, o);
    const int64_t op = __shfl_xor_sync(kFullMask, p, o);
    if (arg_better(ov, op, v, p)) {
      v = ov;
      p = op;
    }
  }
}

}  // namespace cuda
}  // namespace eswn_ops
