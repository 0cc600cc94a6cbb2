// linear_segment_max / linear_segment_max_backward kernels.
//
// Forward: one warp per segment. The block keeps weight^T (Cin x CmidP, CmidP = Cmid rounded up
// to 16, zero padded) and bias in shared memory. The warp walks its segment in tiles of 32 rows:
// the tile (32 rows x KC = 32 input columns at a time) is gathered row by row (coalesced) into
// the warp's shared-memory buffer (row stride KC + 1, conflict free), then lane i computes the 16
// outputs y[c] = bias[c] + sum_k x[row_i, k] * w[c, k] (fp32 / fp64 accumulation, ascending k)
// for its row, reading w^T with uniform (broadcast) 16-byte shared loads. It keeps a running
// (max, position) per channel; the 32 lanes are then merged by a reduce-scatter butterfly (16 ->
// 8 -> 4 -> 2 -> 1 channels per lane, arg_better total order), after which the even lanes hold
// one channel each and write out/arg coalesced. Cmid > 16 loops over chunks of 16 channels
// (re-gathering the tile). (E, Cmid) is never materialised; x is read once when Cmid <= 16.
//
// Backward:
//  * grad_x: one warp per segment; for each distinct row among arg[s, :] (first occurrence in
//    channel order) the warp sums grad_out[s, c] * weight[c, :] over the channels c with that
//    row (ascending c, lanes own input columns) and writes the row once into the zero-filled
//    grad_x. Rows are disjoint across segments, so there are no write conflicts.
//  * grad_weight / grad_bias: deterministic two-stage reduction. Stage 1: block b owns the fixed
//    segment range [b*SPB, (b+1)*SPB) (SPB depends on S only) and thread pairs (c, k) (k == Cin:
//    bias) sum grad_out[s,c] * x[arg[s,c], k] over that range in ascending s into
//    partial[(c*(Cin+1)+k) * NB + b]. Stage 2: one block per (c, k) sums its NB partials in a
//    fixed strided order + fixed shared-memory tree. No atomics.
#pragma once

#include "reducer.cuh"

namespace eswn_ops {
namespace cuda {

constexpr int kLinCh = 16;   // output channels per pass (accumulators per lane)
constexpr int kLinKC = 32;   // input columns per gathered tile
constexpr int kLinTileStride = kLinKC + 1;

template <typename T>
__device__ __forceinline__ void load16(const T* p, T (&w)[kLinCh]) {
  if constexpr (std::is_same<T, float>::value) {
#pragma unroll
    for (int q = 0; q < 4; ++q) {
      const float4 t = reinterpret_cast<const float4*>(p)[q];
      w[4 * q] = t.x;
      w[4 * q + 1] = t.y;
      w[4 * q + 2] = t.z;
      w[4 * q + 3] = t.w;
    }
  } else {
#pragma unroll
    for (int q = 0; q < 8; ++q) {
      const double2 t = reinterpret_cast<const double2*>(p)[q];
      w[2 * q] = t.x;
      w[2 * q + 1] = t.y;
    }
  }
}

// Shared memory layout (elements of acc): wT [Cin * CmidP] | bias [CmidP] | tiles [wpb * 32 * 33]
inline size_t linear_smem_bytes(int64_t Cin, int64_t CmidP, int64_t wpb, size_t acc_size) {
  return static_cast<size_t>(Cin * CmidP + CmidP + wpb * 32 * kLinTileStride) * acc_size;
}

template <typename scalar_t, typename ptr_t, typename perm_t>
__global__ void __launch_bounds__(256)
    linear_segment_max_kernel(const scalar_t* __restrict__ x, const scalar_t* __restrict__ weight,
                              const scalar_t* __restrict__ bias, const ptr_t* __restrict__ ptr,
                              const perm_t* __restrict__ perm, scalar_t* __restrict__ out,
                              int64_t* __restrict__ arg, int64_t S, int64_t E, int Cin,
                              int Cmid) {
  using acc = acc_t<scalar_t>;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  acc* wT = reinterpret_cast<acc*>(smem_raw);
  const int CmidP = ((Cmid + kLinCh - 1) / kLinCh) * kLinCh;
  acc* bsh = wT + static_cast<int64_t>(Cin) * CmidP;
  acc* tiles = bsh + CmidP;
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  acc* tile = tiles + static_cast<int64_t>(warp) * 32 * kLinTileStride;

  for (int64_t i = threadIdx.x; i < static_cast<int64_t>(Cin) * CmidP; i += blockDim.x) {
    const int k = static_cast<int>(i / CmidP);
    const int c = static_cast<int>(i - static_cast<int64_t>(k) * CmidP);
    wT[i] = c < Cmid ? static_cast<acc>(weight[static_cast<int64_t>(c) * Cin + k]) : acc(0);
  }
  for (int c = threadIdx.x; c < CmidP; c += blockDim.x)
    bsh[c] = c < Cmid ? static_cast<acc>(bias[c]) : acc(0);
  __syncthreads();

  for (int64_t s = warp_first(); s < S; s += warp_step()) {
    int64_t lo, hi;
    seg_bounds(ptr, s, E, lo, hi);
    for (int c0 = 0; c0 < Cmid; c0 += kLinCh) {
      acc best[kLinCh];
      int64_t pos[kLinCh];
#pragma unroll
      for (int c = 0; c < kLinCh; ++c) {
        best[c] = acc(0);
        pos[c] = -1;
      }
      for (int64_t t0 = lo; t0 < hi; t0 += 32) {
        const int nrows = static_cast<int>((hi - t0) < 32 ? (hi - t0) : 32);
        const int64_t p = t0 + lane;
        const int64_t myrow = lane < nrows ? row_of(perm, p, E) : int64_t{-1};
        acc y[kLinCh];
#pragma unroll
        for (int c = 0; c < kLinCh; ++c) y[c] = bsh[c0 + c];
        for (int k0 = 0; k0 < Cin; k0 += kLinKC) {
          const int kc = (Cin - k0) < kLinKC ? (Cin - k0) : kLinKC;
          __syncwarp();
          // gather: one coalesced row segment per step (row i's index comes from lane i)
#pragma unroll 4
          for (int i = 0; i < nrows; ++i) {
            const int64_t r = __shfl_sync(kFullMask, myrow, i);
            if (lane < kc)
              tile[i * kLinTileStride + lane] =
                  r >= 0 ? static_cast<acc>(x[r * Cin + k0 + lane]) : acc(0);
          }
          __syncwarp();
          if (myrow >= 0) {
            const acc* trow = tile + lane * kLinTileStride;
            for (int kk = 0; kk < kc; ++kk) {
              const acc xv = trow[kk];
              acc w[kLinCh];
              load16(wT + static_cast<int64_t>(k0 + kk) * CmidP + c0, w);
#pragma unroll
              for (int c = 0; c < kLinCh; ++c) y[c] = fma(xv, w[c], y[c]);
            }
          }
        }
        if (myrow >= 0) {
#pragma unroll
          for (int c = 0; c < kLinCh; ++c)
            if (arg_better(y[c], p, best[c], pos[c])) {
              best[c] = y[c];
              pos[c] = p;
            }
        }
      }
      // reduce-scatter over the 32 lanes: after the steps with offsets 16, 8, 4, 2 lane l holds
      // channel (l >> 1) & 15 in best[0]; offset 1 merges the last pair.
#define ESWN_RS_STEP(OFF, HALF)                                               \
  {                                                                           \
    const bool up = (lane & (OFF)) != 0;                                      \
    _Pragma("unroll") for (int j = 0; j < (HALF); ++j) {                      \
      const acc sv = up ? best[j] : best[j + (HALF)];                         \
      const int64_t sp = up ? pos[j] : pos[j + (HALF)];                       \
      acc kv = up ? best[j + (HALF)] : best[j];                               \
      int64_t kp = up ? pos[j + (HALF)] : pos[j];                             \
      const acc rv = __shfl_xor_sync(kFullMask, sv, (OFF));                   \
      const int64_t rp = __shfl_xor_sync(kFullMask, sp, (OFF));               \
      if (arg_better(rv, rp, kv, kp)) {                                       \
        kv = rv;                                                              \
        kp = rp;                                                              \
      }                                                                       \
      best[j] = kv;                                                           \
      pos[j] = kp;                                                            \
    }                                                                         \
  }
      ESWN_RS_STEP(16, 8)
      ESWN_RS_STEP(8, 4)
      ESWN_RS_STEP(4, 2)
      ESWN_RS_STEP(2, 1)
#undef ESWN_RS_STEP
      {
        const acc rv = __shfl_xor_sync(kFullMask, best[0], 1);
        const int64_t rp = __shfl_xor_sync(kFullMask, pos[0], 1);
        if (arg_better(rv, rp, best[0], pos[0])) {
          best[0] = rv;
          pos[0] = rp;
        }
      }
      const int ch = c0 + ((lane >> 1) & 15);
      if ((lane & 1) == 0 && ch < Cmid) {
        const bool found = pos[0] >= 0;
        out[s * Cmid + ch] = found ? static_cast<scalar_t>(best[0]) : scalar_t(0);
        arg[s * Cmid + ch] = found ? row_of(perm, pos[0], E) : int64_t{-1};
      }
    }
  }
}

// grad_x (zero-filled by the caller): one warp per segment.
template <typename scalar_t>
__global__ void linear_segment_max_backward_x_kernel(const scalar_t* __restrict__ grad_out,
                                                     const int64_t* __restrict__ arg,
                                                     const scalar_t* __restrict__ weight,
                                                     scalar_t* __restrict__ grad_x, int64_t S,
                                                     int64_t E, int Cin, int Cmid) {
  using acc = acc_t<scalar_t>;
  const int lane = threadIdx.x & 31;
  for (int64_t s = warp_first(); s < S; s += warp_step()) {
    const int64_t* a = arg + s * Cmid;
    const scalar_t* g = grad_out + s * Cmid;
    for (int c = 0; c < Cmid; ++c) {
      const int64_t e = a[c];
      if (e < 0 || e >= E) continue;
      bool first = true;
      for (int cb = 0; cb < c; cb += 32) {
        const int cc = cb + lane;
        const bool dup = cc < c && a[cc] == e;
        if (__any_sync(kFullMask, dup)) {
          first = false;
          break;
        }
      }
      if (!first) continue;
      for (int kb = 0; kb < Cin; kb += 32) {
        const int k = kb + lane;
        acc sum = acc(0);
        for (int cb = c; cb < Cmid; cb += 32) {
          const int cc = cb + lane;
          unsigned m = __ballot_sync(kFullMask, cc < Cmid && a[cc] == e);
          while (m) {
            const int bit = __ffs(m) - 1;
            m &= m - 1;
            const int ch = cb + bit;
            if (k < Cin)
              sum = fma(static_cast<acc>(g[ch]),
                        static_cast<acc>(weight[static_cast<int64_t>(ch) * Cin + k]), sum);
          }
        }
        if (k < Cin) grad_x[e * Cin + k] = static_cast<scalar_t>(sum);
      }
    }
  }
}

// Stage 1 of grad_weight / grad_bias.
template <typename scalar_t>
__global__ void linear_segment_max_backward_w_partial_kernel(
    const scalar_t* __restrict__ grad_out, const int64_t* __restrict__ arg,
    const scalar_t* __restrict__ x, acc_t<scalar_t>* __restrict__ partial, int64_t S, int64_t E,
    int Cin, int Cmid, int64_t spb, int64_t nb) {
  using acc = acc_t<scalar_t>;
  const int64_t b = blockIdx.x;
  const int64_t s0 = b * spb;
  const int64_t s1 = (s0 + spb) < S ? (s0 + spb) : S;
  const int64_t P = static_cast<int64_t>(Cmid) * (Cin + 1);
  for (int64_t q = threadIdx.x; q < P; q += blockDim.x) {
    const int c = static_cast<int>(q / (Cin + 1));
    const int k = static_cast<int>(q - static_cast<int64_t>(c) * (Cin + 1));
    acc sum = acc(0);
    int64_t s = s0;
    for (; s + 4 <= s1; s += 4) {
      int64_t e[4];
      acc gv[4], xv[4];
#pragma unroll
      for (int u = 0; u < 4; ++u) {
        e[u] = arg[(s + u) * Cmid + c];
        gv[u] = static_cast<acc>(grad_out[(s + u) * Cmid + c]);
      }
#pragma unroll
      for (int u = 0; u < 4; ++u) {
        const bool ok = e[u] >= 0 && e[u] < E;
        xv[u] = ok ? (k < Cin ? static_cast<acc>(x[e[u] * Cin + k]) : acc(1)) : acc(0);
        if (!ok) gv[u] = acc(0);
      }
#pragma unroll
      for (int u = 0; u < 4; ++u) sum = fma(gv[u], xv[u], sum);
    }
    for (; s < s1; ++s) {
      const int64_t e = arg[s * Cmid + c];
      if (e >= 0 && e < E) {
        const acc xv = k < Cin ? static_cast<acc>(x[e * Cin + k]) : acc(1);
        sum = fma(static_cast<acc>(grad_out[s * Cmid + c]), xv, sum);
      }
    }
    partial[q * nb + b] = sum;
  }
}

// Stage 2: one block of 256 threads per (c, k).
template <typename scalar_t>
__global__ void __launch_bounds__(256)
    linear_segment_max_backward_w_final_kernel(const acc_t<scalar_t>* __restrict__ partial,
                                               scalar_t* __restrict__ grad_weight,
                                               scalar_t* __restrict__ grad_bias, int Cin,
                                               int Cmid, int64_t nb) {
  using acc = acc_t<scalar_t>;
  __shared__ acc red[256];
  const int64_t P = static_cast<int64_t>(Cmid) * (Cin + 1);
  for (int64_t q = blockIdx.x; q < P; q += gridDim.x) {
    acc sum = acc(0);
    for (int64_t i = threadIdx.x; i < nb; i += blockDim.x) sum += partial[q * nb + i];
    red[threadIdx.x] = sum;
    __syncthreads();
    for (int h = 128; h > 0; h >>= 1) {
      if (threadIdx.x < h) red[threadIdx.x] += red[threadIdx.x + h];
      __syncthreads();
    }
    if (threadIdx.x == 0) {
      const int c = static_cast<int>(q / (Cin + 1));
      const int k = static_cast<int>(q - static_cast<int64_t>(c) * (Cin + 1));
      if (k < Cin)
        grad_weight[static_cast<int64_t>(c) * Cin + k] = static_cast<scalar_t>(red[0]);
      else
        grad_bias[c] = static_cast<scalar_t>(red[0]);
    }
    __syncthreads();
  }
}

}  // namespace cuda
}  // namespace eswn_ops
