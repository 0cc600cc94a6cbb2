// segment_softmax / segment_softmax_backward kernels.
//
// Warp-per-segment mapping of segment_max (R row slots x G channel lanes, VEC channels per
// lane). Forward: pass 1 NaN-propagating max (shift = max if finite else 0, as the reference),
// pass 2 sum of exp(x - shift), pass 3 write exp(x - shift) / sum or x - shift - log(sum).
// Backward: pass 1 sum of grad*out (softmax) or grad (log), pass 2 write. Each lane sums in
// ascending position, lanes combine by a fixed xor butterfly (deterministic). When the
// segment fits one round (R * U rows) the loaded rows stay in registers between passes, so x
// is read once; longer segments re-read (from L1/L2).
#pragma once

#include "segment_max.cuh"

namespace eswn_ops {
namespace cuda {

// One segment [lo, hi) for the calling warp (lane = its lane): the loop body of
// segment_softmax_kernel, also the v2 kernel's path for segments too long for a shared batch.
template <typename scalar_t, typename perm_t, int VEC>
__device__ __forceinline__ void segment_softmax_one(const scalar_t* __restrict__ x,
                                                    const perm_t* __restrict__ perm,
                                                    scalar_t* __restrict__ out, int64_t lo,
                                                    int64_t hi, int64_t E, int64_t C, int G,
                                                    bool log_mode, int lane) {
  using acc = acc_t<scalar_t>;
  constexpr int U = kSegUnroll;
  if (hi == lo) return;
  const int64_t NV = C / VEC;
  const int R = kWarpSize / G;
  const int slot = lane / G;
  const int cv0 = lane & (G - 1);
  const int64_t step = static_cast<int64_t>(R) * U;
  const bool single = (hi - lo) <= step;
  for (int64_t cvb = 0; cvb < NV; cvb += G) {
    const int64_t cv = cvb + cv0;
    const bool active = cv < NV;
    int64_t rows[U];
    Vec<scalar_t, VEC> vals[U];
    acc mx[VEC];
#pragma unroll
    for (int v = 0; v < VEC; ++v) mx[v] = -std::numeric_limits<acc>::infinity();
    // pass 1: max
    for (int64_t p0 = lo + slot; p0 < hi; p0 += step) {
      round_load<U>(x, perm, p0, R, hi, E, active, C, cv, rows, vals);
#pragma unroll
      for (int u = 0; u < U; ++u)
        if (rows[u] >= 0) {
#pragma unroll
          for (int v = 0; v < VEC; ++v) mx[v] = nan_max(mx[v], static_cast<acc>(vals[u].v[v]));
        }
    }
    const bool have = lo + slot < hi;  // this lane's row slot has rows (rows[] valid if single)
    acc shift[VEC], den[VEC];
#pragma unroll
    for (int v = 0; v < VEC; ++v) {
      const acc m = butterfly_max(mx[v], G);
      shift[v] = dev_isfinite(m) ? m : acc(0);
      den[v] = acc(0);
    }
    // pass 2: sum of exp
    if (single) {
      if (have) {
#pragma unroll
        for (int u = 0; u < U; ++u)
          if (rows[u] >= 0) {
#pragma unroll
            for (int v = 0; v < VEC; ++v)
              den[v] += dev_exp(static_cast<acc>(vals[u].v[v]) - shift[v]);
          }
      }
    } else if (active) {
      for (int64_t p = lo + slot; p < hi; p += R) {
        const int64_t row = row_of(perm, p, E);
        if (row < 0) continue;
        const Vec<scalar_t, VEC> val = load_vec<scalar_t, VEC>(x + row * C + cv * VEC);
#pragma unroll
        for (int v = 0; v < VEC; ++v) den[v] += dev_exp(static_cast<acc>(val.v[v]) - shift[v]);
      }
    }
    acc lden[VEC];
#pragma unroll
    for (int v = 0; v < VEC; ++v) {
      den[v] = butterfly_sum(den[v], G);
      lden[v] = dev_log(den[v]);
    }
    // pass 3: write
    auto emit = [&](const Vec<scalar_t, VEC>& val, int64_t row) {
      Vec<scalar_t, VEC> o;
#pragma unroll
      for (int v = 0; v < VEC; ++v) {
        const acc sh = static_cast<acc>(val.v[v]) - shift[v];
        o.v[v] = static_cast<scalar_t>(log_mode ? sh - lden[v] : dev_exp(sh) / den[v]);
      }
      store_vec<scalar_t, VEC>(out + row * C + cv * VEC, o);
    };
    if (single) {
      if (have) {
#pragma unroll
        for (int u = 0; u < U; ++u)
          if (rows[u] >= 0) emit(vals[u], rows[u]);
      }
    } else if (active) {
      for (int64_t p = lo + slot; p < hi; p += R) {
        const int64_t row = row_of(perm, p, E);
        if (row < 0) continue;
        emit(load_vec<scalar_t, VEC>(x + row * C + cv * VEC), row);
      }
    }
  }
}

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC>
__global__ void __launch_bounds__(kSegWarpsPerBlock * 32)
    segment_softmax_kernel(const scalar_t* __restrict__ x, const ptr_t* __restrict__ ptr,
                           const perm_t* __restrict__ perm, scalar_t* __restrict__ out,
                           int64_t S, int64_t E, int64_t C, int G, bool log_mode) {
  const int lane = threadIdx.x & 31;
  for (int64_t s = warp_first(); s < S; s += warp_step()) {
    int64_t lo, hi;
    seg_bounds(ptr, s, E, lo, hi);
    segment_softmax_one<scalar_t, perm_t, VEC>(x, perm, out, lo, hi, E, C, G, log_mode, lane);
  }
}

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC>
__global__ void __launch_bounds__(kSegWarpsPerBlock * 32)
    segment_softmax_backward_kernel(const scalar_t* __restrict__ grad,
                                    const scalar_t* __restrict__ y,
                                    const ptr_t* __restrict__ ptr,
                                    const perm_t* __restrict__ perm,
                                    scalar_t* __restrict__ grad_x, int64_t S, int64_t E,
                                    int64_t C, int G, bool log_mode) {
  using acc = acc_t<scalar_t>;
  constexpr int U = kSegUnroll;
  const int lane = threadIdx.x & 31;
  const int64_t NV = C / VEC;
  const int R = kWarpSize / G;
  const int slot = lane / G;
  const int cv0 = lane & (G - 1);
  const int64_t step = static_cast<int64_t>(R) * U;
  for (int64_t s = warp_first(); s < S; s += warp_step()) {
    int64_t lo, hi;
    seg_bounds(ptr, s, E, lo, hi);
    if (hi == lo) continue;
    const bool single = (hi - lo) <= step;
    for (int64_t cvb = 0; cvb < NV; cvb += G) {
      const int64_t cv = cvb + cv0;
      const bool active = cv < NV;
      int64_t rows[U];
      Vec<scalar_t, VEC> gv[U], yv[U];
      acc sum[VEC];
#pragma unroll
      for (int v = 0; v < VEC; ++v) sum[v] = acc(0);
      for (int64_t p0 = lo + slot; p0 < hi; p0 += step) {
        round_rows<U>(perm, p0, R, hi, E, active, rows);
#pragma unroll
        for (int u = 0; u < U; ++u)
          if (rows[u] >= 0) {
            gv[u] = load_vec<scalar_t, VEC>(grad + rows[u] * C + cv * VEC);
            yv[u] = load_vec<scalar_t, VEC>(y + rows[u] * C + cv * VEC);
          }
#pragma unroll
        for (int u = 0; u < U; ++u)
          if (rows[u] >= 0) {
#pragma unroll
            for (int v = 0; v < VEC; ++v) {
              const acc g = static_cast<acc>(gv[u].v[v]);
              sum[v] += log_mode ? g : g * static_cast<acc>(yv[u].v[v]);
            }
          }
      }
      const bool have = lo + slot < hi;
#pragma unroll
      for (int v = 0; v < VEC; ++v) sum[v] = butterfly_sum(sum[v], G);
      auto emit = [&](const Vec<scalar_t, VEC>& g, const Vec<scalar_t, VEC>& yy, int64_t row) {
        Vec<scalar_t, VEC> o;
#pragma unroll
        for (int v = 0; v < VEC; ++v) {
          const acc gg = static_cast<acc>(g.v[v]);
          const acc yo = static_cast<acc>(yy.v[v]);
          o.v[v] = static_cast<scalar_t>(log_mode ? gg - dev_exp(yo) * sum[v]
                                                  : yo * (gg - sum[v]));
        }
        store_vec<scalar_t, VEC>(grad_x + row * C + cv * VEC, o);
      };
      if (single) {
        if (have) {
#pragma unroll
          for (int u = 0; u < U; ++u)
            if (rows[u] >= 0) emit(gv[u], yv[u], rows[u]);
        }
      } else if (active) {
        for (int64_t p = lo + slot; p < hi; p += R) {
          const int64_t row = row_of(perm, p, E);
          if (row < 0) continue;
          emit(load_vec<scalar_t, VEC>(grad + row * C + cv * VEC),
               load_vec<scalar_t, VEC>(y + row * C + cv * VEC), row);
        }
      }
    }
  }
}

}  // namespace cuda
}  // namespace eswn_ops
