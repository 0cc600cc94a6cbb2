// segment_max / segment_max_backward kernels.
//
// Mapping: one warp per segment (grid-stride over segments). The 32 lanes form R row slots of
// G lanes; a lane owns VEC consecutive channels (a 16-byte vector when C % VEC == 0 and x is
// 16-byte aligned, else VEC = 1) and the row slot r walks positions lo + r, lo + r + R, ...
// U rows at a time (U independent loads in flight). Per lane the running (max, position) is
// kept in ascending position; the R slots are then combined by arg_better (a total order, so
// the result is the sequential first-max). Traffic: x read once, perm read once, out/arg
// written once.
#pragma once

#include "reducer.cuh"

namespace eswn_ops {
namespace cuda {

constexpr int kSegWarpsPerBlock = 8;
constexpr int kSegUnroll = 4;

// The calling lane's U rows of one round of a segment walk: positions p0 + u * R (u < U); -1
// past hi, for an inactive lane and for a perm entry out of range.
template <int U, typename perm_t>
__device__ __forceinline__ void round_rows(const perm_t* __restrict__ perm, int64_t p0, int R,
                                           int64_t hi, int64_t E, bool active,
                                           int64_t (&rows)[U]) {
#pragma unroll
  for (int u = 0; u < U; ++u) {
    const int64_t p = p0 + static_cast<int64_t>(u) * R;
    rows[u] = (active && p < hi) ? row_of(perm, p, E) : int64_t{-1};
  }
}

// round_rows, then the VEC channels at vector column cv of those rows (all U loads issued
// before any is used).
template <int U, typename scalar_t, int VEC, typename perm_t>
__device__ __forceinline__ void round_load(const scalar_t* __restrict__ x,
                                           const perm_t* __restrict__ perm, int64_t p0, int R,
                                           int64_t hi, int64_t E, bool active, int64_t C,
                                           int64_t cv, int64_t (&rows)[U],
                                           Vec<scalar_t, VEC> (&vals)[U]) {
  round_rows<U>(perm, p0, R, hi, E, active, rows);
#pragma unroll
  for (int u = 0; u < U; ++u)
    if (rows[u] >= 0) vals[u] = load_vec<scalar_t, VEC>(x + rows[u] * C + cv * VEC);
}

// One segment [lo, hi) for the calling warp (lane = its lane): the loop body of
// segment_max_kernel, also the v2 kernels' path for segments too long for a shared batch.
template <typename scalar_t, typename perm_t, int VEC>
__device__ __forceinline__ void segment_max_one(const scalar_t* __restrict__ x,
                                                const perm_t* __restrict__ perm,
                                                scalar_t* __restrict__ out,
                                                int64_t* __restrict__ arg, int64_t s, int64_t lo,
                                                int64_t hi, int64_t E, int64_t C, int G,
                                                int lane) {
  using acc = acc_t<scalar_t>;
  constexpr int U = kSegUnroll;
  const int64_t NV = C / VEC;
  const int R = kWarpSize / G;
  const int slot = lane / G;
  const int cv0 = lane & (G - 1);
  for (int64_t cvb = 0; cvb < NV; cvb += G) {
    const int64_t cv = cvb + cv0;
    const bool active = cv < NV;
    acc best[VEC];
    int64_t bpos[VEC];
#pragma unroll
    for (int v = 0; v < VEC; ++v) {
      best[v] = acc(0);
      bpos[v] = -1;
    }
    for (int64_t p0 = lo + slot; p0 < hi; p0 += static_cast<int64_t>(R) * U) {
      int64_t rows[U];
      Vec<scalar_t, VEC> vals[U];
      round_load<U>(x, perm, p0, R, hi, E, active, C, cv, rows, vals);
#pragma unroll
      for (int u = 0; u < U; ++u) {
        if (rows[u] >= 0) {
          const int64_t p = p0 + static_cast<int64_t>(u) * R;
#pragma unroll
          for (int v = 0; v < VEC; ++v) {
            const acc val = static_cast<acc>(vals[u].v[v]);
            if (arg_better(val, p, best[v], bpos[v])) {
              best[v] = val;
              bpos[v] = p;
            }
          }
        }
      }
    }
#pragma unroll
    for (int v = 0; v < VEC; ++v) butterfly_argmax(best[v], bpos[v], G);
    if (slot == 0 && active) {
      Vec<scalar_t, VEC> o;
      int64_t* a = arg + s * C + cv * VEC;
#pragma unroll
      for (int v = 0; v < VEC; ++v) {
        const bool found = bpos[v] >= 0;
        o.v[v] = found ? static_cast<scalar_t>(best[v]) : scalar_t(0);
        a[v] = found ? row_of(perm, bpos[v], E) : int64_t{-1};
      }
      store_vec<scalar_t, VEC>(out + s * C + cv * VEC, o);
    }
  }
}

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC>
__global__ void __launch_bounds__(kSegWarpsPerBlock * 32)
    segment_max_kernel(const scalar_t* __restrict__ x, const ptr_t* __restrict__ ptr,
                       const perm_t* __restrict__ perm, scalar_t* __restrict__ out,
                       int64_t* __restrict__ arg, int64_t S, int64_t E, int64_t C, int G) {
  const int lane = threadIdx.x & 31;
  for (int64_t s = warp_first(); s < S; s += warp_step()) {
    int64_t lo, hi;
    seg_bounds(ptr, s, E, lo, hi);
    segment_max_one<scalar_t, perm_t, VEC>(x, perm, out, arg, s, lo, hi, E, C, G, lane);
  }
}

// grad_x (zero-filled by the caller) [arg[s,c], c] = grad_out[s,c]. Rows are disjoint across
// segments, so every element is written by at most one (s, c) for valid inputs.
template <typename scalar_t>
__global__ void segment_max_backward_kernel(const scalar_t* __restrict__ grad_out,
                                            const int64_t* __restrict__ arg,
                                            scalar_t* __restrict__ grad_x, int64_t total,
                                            int64_t C, int64_t num_rows) {
  for (int64_t i = thread_first(); i < total; i += thread_step()) {
    const int64_t a = arg[i];
    if (a >= 0 && a < num_rows) {
      const int64_t c = i % C;
      grad_x[a * C + c] = grad_out[i];
    }
  }
}

}  // namespace cuda
}  // namespace eswn_ops
