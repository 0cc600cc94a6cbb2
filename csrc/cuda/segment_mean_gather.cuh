// segment_mean_gather kernel (also its own backward).
//
// Same warp-per-segment mapping as segment_max (R row slots x G channel lanes, VEC channels per
// lane). Pass 1 sums the segment's rows in ascending position per lane (acc type), then a fixed
// xor butterfly over the row slots; pass 2 writes the mean to every row of the segment (the
// rows of pass 1 are kept in registers when the segment fits one round of R * U rows).
// Traffic: x read once, out written once, perm read once (twice for long segments, from cache).
#pragma once

#include "segment_max.cuh"

namespace eswn_ops {
namespace cuda {

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC>
__global__ void __launch_bounds__(kSegWarpsPerBlock * 32)
    segment_mean_gather_kernel(const scalar_t* __restrict__ x, const ptr_t* __restrict__ ptr,
                               const perm_t* __restrict__ perm, scalar_t* __restrict__ out,
                               int64_t S, int64_t E, int64_t C, int G) {
  using acc = acc_t<scalar_t>;
  constexpr int U = kSegUnroll;
  const int lane = threadIdx.x & 31;
  const int64_t NV = C / VEC;
  const int R = kWarpSize / G;
  const int slot = lane / G;
  const int cv0 = lane & (G - 1);
  for (int64_t s = warp_first(); s < S; s += warp_step()) {
    int64_t lo, hi;
    seg_bounds(ptr, s, E, lo, hi);
    const int64_t cnt = hi - lo;
    if (cnt == 0) continue;  // uniform across the warp
    const bool single = cnt <= static_cast<int64_t>(R) * U;
    for (int64_t cvb = 0; cvb < NV; cvb += G) {
      const int64_t cv = cvb + cv0;
      const bool active = cv < NV;
      acc sum[VEC];
#pragma unroll
      for (int v = 0; v < VEC; ++v) sum[v] = acc(0);
      int64_t rows[U];
      for (int64_t p0 = lo + slot; p0 < hi; p0 += static_cast<int64_t>(R) * U) {
        Vec<scalar_t, VEC> vals[U];
        round_load<U>(x, perm, p0, R, hi, E, active, C, cv, rows, vals);
#pragma unroll
        for (int u = 0; u < U; ++u)
          if (rows[u] >= 0) {
#pragma unroll
            for (int v = 0; v < VEC; ++v) sum[v] += static_cast<acc>(vals[u].v[v]);
          }
      }
      Vec<scalar_t, VEC> mean;
#pragma unroll
      for (int v = 0; v < VEC; ++v) {
        const acc t = butterfly_sum(sum[v], G);
        mean.v[v] = static_cast<scalar_t>(t / static_cast<acc>(cnt));
      }
      if (single) {
        // rows[] still holds this lane's rows (slot + u * R, u < U), or -1.
        if (lo + slot < hi) {
#pragma unroll
          for (int u = 0; u < U; ++u)
            if (rows[u] >= 0) store_vec<scalar_t, VEC>(out + rows[u] * C + cv * VEC, mean);
        }
      } else if (active) {
        for (int64_t p = lo + slot; p < hi; p += R) {
          const int64_t row = row_of(perm, p, E);
          if (row >= 0) store_vec<scalar_t, VEC>(out + row * C + cv * VEC, mean);
        }
      }
    }
  }
}

}  // namespace cuda
}  // namespace eswn_ops
