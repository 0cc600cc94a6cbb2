// radius_edges / radius_edges_backward kernels.
//
// Canonical squared distance: warp_d2(a, b) = sum_d (a_d - b_d)^2 computed by one warp (lane l
// sums d = l, l+32, ... with fma in the compute type, then a fixed xor butterfly). Every final
// hit decision and every output distance comes from warp_d2 (or from lane_d2, radius_screen.cuh:
// one thread computing the same value bit for bit), or from a screen whose error bound
// guarantees the same decision, so the count, fill and select passes always agree.
//
// ==== float, variant "new" (default; kernels in radius_screen.cuh) ====
// ESWN_RADIUS_VARIANT=old (read once per process) selects the v1 kernels described further down.
//
// 1. sqnorm_flag_kernel: |x|^2 per row (fp32, warp butterfly) and the non-finite flags, one read.
// 2. Screen, ONE pass over 128 x 128 tiles (A rows x B columns of one pair), 128 threads:
//    - K in chunks of 32 floats through a 3-stage cp.async pipeline (16-byte cp.async.cg with
//      zero fill past the pair's rows / past D; rows padded to 36 floats so that both the
//      cp.async stores and the ldmatrix reads are bank-conflict free); 110.6 KB of shared
//      memory, 2 blocks per SM (carveout set to max shared);
//    - 4 warps of 64 x 64: per 8-wide k-step, 8 ldmatrix.x4 and 32 mma.sync.m16n8k8 TF32 (fp32
//      accumulate); the operands are the raw fp32 bits (no conversion instructions);
//    - classification straight from the accumulator registers: ev = (sa - r2 + sb) - 2 dot
//      ~ d2 - r2 and a per-pair margin marg; |ev| > marg decides (hit if ev < 0), else "band";
//      hit / band bits are OR-combined over the mma quad (shuffles) into per-row words in shared
//      memory (bit i of word q of tile row rl <-> column col0 + 32 q + i);
//    - band: one warp per row, lane l takes columns 32 q + l, each band element gets its exact
//      canonical distance from lane_d2 (one thread, float4 loads, no warp-wide reduction) and
//      the resolved bits are ballot-ORed into the hit words;
//    - per (row, column tile) slot: the hit count (slot_counts) and, for the rows covered by the
//      bitmask budget, the slot's 4 hit words (one uint4) in the bitmask.
// 3. radius_row_inplace_kernel (warp per row): hits, kept = min(hits, k), slot counts -> within-
//    row slot offsets in place; at::cumsum gives the row ends; one host sync reads the total and
//    the non-finite flags (before any output is allocated).
// 4. Fill, rows covered by the bitmask: radius_mask_fill_kernel, warp per row, walks the row's
//    words (popcount prefix sums), stages the set bits' columns in shared memory and writes the
//    edges 32 at a time; the warp computes their distances 4 at a time (8 lanes an edge, the A
//    row in registers; radius_screen.cuh), dist = sqrt(warp_d2): the same bits the v1 kernel
//    wrote (tests/cuda_radius_fill_check.py compares the fill paths bit for bit on the card).
//    Positions incl[n] - hits[n] + rank: ascending dst, canonical order.
// 5. Fill, rows past the bitmask budget: the same screen kernel again (FILL = true; same tiles,
//    same instructions in the same order, so the same accumulators and the same decisions), over
//    the tiles holding such rows only (blocks blk_begin..), writing at incl - hits + slot offset +
//    rank within the slot.
// 6. max_neighbors: rows with hits > k go to radius_select_kernel as in v1 (warp_d2 keys).
//
// Bitmask memory. The mask is 16 bytes per slot = NA x ceil(M_pair / 128) x 16 B, i.e. M/8 bytes
// per A row (1/32 of a float N x M buffer; 16 MiB at the benchmark size B = 8, N = M = 4096).
// It is written before the edge count is known, so its size cannot be tied to the output;
// instead it is capped at ESWN_RADIUS_MASK_BYTES (default 32 MiB = 2^28 (n, m) pairs): the rows
// that fit (a prefix of the rows, since slots are laid out row-major) use the bitmask, the rest
// is recomputed by the FILL screen (the v1 two-pass cost for those rows only; 0 = always two
// passes). At the benchmark size: output 20 MiB, peak of this op's own allocations ~41 MiB
// (output + 16 MiB mask + 4 MiB slot counts + < 1 MiB; v1: ~29 MiB), below the 53.5 MiB peak
// measured for v1 - which, v1's own allocations being ~29 MiB, is most likely the Python-side
// isfinite check (an fp32 |x| temporary of 30 MiB) before the op runs (inferred, not measured).
// Expected peak / output: unchanged at ~2.7 (limit 4).
//
// Margin (rigorous, evaluated in fp32 with __f*_rn intrinsics so that no contraction can make two
// instantiations decide differently). Notation: A = |a|^2, Bn = |b|^2, P = a.b and d = A + Bn - 2P
// exact (from the fp32 inputs); u = 2^-24; L = ceil(D/32) + 5 (fma chain + xor tree);
// gamma(n) = n u / (1 - n u).
//   - sa, sb (sqnorm): |sa - A| <= gamma(L) A.
//   - canonical w (warp_d2, incl. the fp32 difference a_d - b_d): |w - d| <= gamma(L + 2) d.
//   - TF32 operands: the raw fp32 bits; truncation to the top 19 bits (what the hardware does),
//     rounding, or none: |x' - x| < ut |x|, ut = 2^-10. Products of tf32 values are exact in
//     fp32; accumulation is modelled as at most 2 ulps per added term of a magnitude bounded by
//     sum |a'_i b'_i| <= (1+ut)^2 |a||b| (Cauchy-Schwarz): rho = (D + 8) 2^-22. So
//     |dot - P| <= eps_d |a||b|, eps_d = (1+ut)^2 - 1 + (1+ut)^2 rho.
//   - flush to zero of subnormal operands / products / partial sums: |dot - P| gets at most
//     2^-126 (sqrt(D) (|a| + |b|) + 2 D + 8) more.
//   - ev = fma(-2, dot, (sa - r2) + sb): 3 roundings, <= 3u (2 (sa + sb) + r2).
//   Then |ev - (d - r2)| <= 2 eps_d |a||b| + (gamma(L) + 6u)(sa + sb) + 3u r2 + (FTZ terms), and
//   with marg >= that + gamma(L+2) r2 (w's own error at d ~ r2):
//     ev < -marg  =>  w <= r2 (hit)        ev > marg  =>  w > r2 (miss)
//   The kernel uses, with slack s = 1 + 2^-4 (covers the fp32 evaluation of marg, sqrt, the
//   gap between |a| and sqrt(sa), the second-order terms; a review's pessimistic model of the
//   MMA reached 0.98 of the bound with s = 1 + 2^-6):
//     marg = cd |a||b| + cl (sa + sb + r2) + cab1 (|a| + |b|) + cab0
//     cd = 2 s eps_d,  cl = s (gamma(L + 2) + 8u),  cab1 = 1.01 s 2^-125 sqrt(D),
//     cab0 = s 2^-125 (2 D + 16),  |a| = sqrt(sa), |b| = sqrt(sb).
//   D = 240, unit vectors: cd = 4.3e-3, cl = 1.5e-6, marg = 4.3e-3 in d2 (v1: 6.1e-3). NaN or
//   +-inf in ev (a norm sum or the accumulator overflowing fp32) falls into the band and is
//   decided exactly; r = inf makes every in-pair pair a hit without the band. On the benchmark
//   data (clustered unit vectors, r = 0.59) a numpy model finds ~1 band pair per 16.7 M pairs:
//   the band recheck costs nothing there; on data whose distances crowd r it costs one lane_d2
//   (2 D floats read) per band pair.
//
// Performance prediction, H100 SXM, B = 8, N = M = 4096, D = 240, 1,048,548 edges
// (made before the first GPU run; v1 measured 4.96 ms, cdist + threshold + nonzero 2.97 ms; v2
// measured on the H100, 2026-12-21: 1.45 ms, 2.04x, against the 0.5-0.7 ms predicted here):
//   - screen: 64.4 GFLOP once (v1: twice). Per SM and 32-wide chunk, 2 blocks move 128 KB
//     through ldmatrix + 64 KB of cp.async stores = 1536 cycles at 128 B/clk, against 1024
//     mma.m16n8k8 (~4-6 cycles each per sub-partition on the legacy mma path): shared-memory
//     bound at ~1365 FLOP/clk/SM = ~315 TFLOPS at 1.75 GHz; at 70-80% of that 220-250 TFLOPS,
//     i.e. 0.26-0.30 ms, + epilogue (~1 classification pass over registers, partly hidden by the
//     other block) and the last-wave tail: ~0.30-0.40 ms. Second limiter: every block streams
//     its 128 A and 128 B rows from L2 (246 KB; 2.0 GB for the 8192 tiles), 6.7 TB/s at 0.3 ms:
//     if the L2 delivers only ~5.5 TB/s the screen is L2-bound at ~0.37 ms (next step then:
//     256 x 128 tiles or cluster multicast).
//   - sqnorm + flags 2 x 31 MB, row kernel, cumsum, sync: ~0.06 ms; mask fill: 1 M lane_d2 =
//     2 GB of L1 traffic (a cluster's 32 xb rows stay L1-hot across the block's 8 rows):
//     ~0.05 ms.
//   - the op's host syncs (ptr read, total read) and the Python-side validation (isfinite,
//     ptr checks), which v1 paid too: ~0.1-0.2 ms.
//   Total ~0.5-0.7 ms (4-6x faster than cdist; target <= 0.99 ms). The biggest unknown is the
//   mma.sync TF32 rate of H100 (if it is 2x the A100 per-SM rate, shared memory binds as above;
//   if it is the A100 rate, ~1024 FLOP/clk/SM: screen ~0.4 ms, total ~0.8 ms).
//   Measured (H100, 2026-12-21, benchmarks/NOTES.md): 1.46 ms wall; screen 0.69 ms, mask fill
//   0.245 ms (one lane per edge: each warp load touched 32 rows), the Python-side isfinite
//   kernels 0.12 ms. Since then the fill computes 4 edges a step with 8 lanes each (predicted
//   ~0.05 ms) and the wrapper leaves the value checks to the op.
//
// Why v1 took 4.96 ms (from its code and ptxas -v; not profiled): two full GEMM passes; the
// tile kernel capped at 128 registers (64 accumulators + 32 prefetch registers + fragments)
// spilled 120-288 bytes into the inner loop; one shared buffer with two barriers per 32-wide
// chunk and a register prefetch only one chunk ahead; scalar WMMA fragment loads and a
// conversion per element; accumulators round-tripped through 67.5 KB of shared memory; and the
// fill pass ran a whole-warp warp_d2 (8 dependent load iterations + 5 shuffles) for each of the
// 1 M hits one after another, 32 in a row in the tiles where a cluster's hits sit. The band
// recheck was not the problem: with v1's 6.1e-3 margin the benchmark data has ~no band pairs.
//
// ==== float, variant "old" (v1) and double ====
// float (fp16 / bf16 are upcast to float first): tensor-core screen. A block takes a 128 x 128
// tile (A rows x B columns) of one pair; 8 warps compute the dot products with TF32 WMMA
// (m16n16k8, K in chunks of 32 through shared memory), the accumulators go to shared memory and
// each warp classifies one row at a time (lanes = columns): d2 ~ |a|^2 + |b|^2 - 2 a.b versus
// r^2 with a rigorous margin (TF32 rounding + fp32 accumulation bound, times 2): clear hits /
// misses are decided by the screen, the band in between by warp_d2. Count mode writes the hit
// count of each (row, column tile) slot; fill mode writes the row's hits in ascending dst at
// row_start + (hits of earlier column tiles of the row) + ballot rank, with dist =
// sqrt(warp_d2).
// double: one warp per A row scans the pair's B nodes in order with warp_d2 (exact, simple).
//
// Between the passes: a per-row kernel turns slot counts into per-row hits and within-row slot
// offsets; rows keep min(hits, k) edges; at::cumsum gives the row ends; one host sync reads the
// total and the non-finite flags.
//
// max_neighbors = k: rows with hits <= k are written by the fill pass; rows with hits > k by the
// select kernel (one block per row, persistent grid): the keys (bits of warp_d2 if <= r^2, else
// UINT64_MAX; non-negative floats order like their bits) of all the pair's B nodes go to a
// per-block global scratch row; a binary search over the key bits finds T, the k-th smallest
// key; the block then writes, in ascending dst, the nodes with key < T and the first
// k - #(key < T) nodes with key == T (ties to the smaller dst).
//
// backward: grad_xa: one warp per A node over its edge range [lower_bound(src, n),
// lower_bound(src, n+1)) in ascending e (lanes own feature columns). grad_xb: edges grouped by a
// stable sort of dst (at::sort stable), one warp per B node over its range in ascending e.
#pragma once

#include <mma.h>

#include "reducer.cuh"

namespace eswn_ops {
namespace cuda {

constexpr int kRTM = 128;          // A rows per tile
constexpr int kRTN = 128;          // B columns per tile
constexpr int kRTK = 32;           // K chunk
constexpr int kRTKP = kRTK + 4;    // padded K stride of the A / B chunks (floats)
constexpr int kRTCP = kRTN + 4;    // padded stride of the dot-product tile
constexpr size_t kRadiusTcSmem =
    (static_cast<size_t>(2 * kRTM * kRTKP) > static_cast<size_t>(kRTM * kRTCP)
         ? static_cast<size_t>(2 * kRTM * kRTKP)
         : static_cast<size_t>(kRTM * kRTCP)) *
    sizeof(float);

// meta (int64, 5 arrays of B+1): pa | pb | block offsets | slot offsets | column tiles per pair
struct RadiusMeta {
  const int64_t* pa;
  const int64_t* pb;
  const int64_t* blk;
  const int64_t* slot;
  const int64_t* tc;
  int64_t B;
};

// Last b in [0, B) with off[b] <= v (off non-decreasing, off[0] <= v).
__device__ __forceinline__ int64_t find_bucket(const int64_t* off, int64_t B, int64_t v) {
  int64_t lo = 0, hi = B - 1;
  while (lo < hi) {
    const int64_t mid = (lo + hi + 1) >> 1;
    if (off[mid] <= v)
      lo = mid;
    else
      hi = mid - 1;
  }
  return lo;
}

// The tile that block `bid` computes: pair b, its row / column tile (rt, ct) of tcn column
// tiles, the pair's first A / B node (a0, b0) and node counts (na, nbn).
struct TileCoord {
  int64_t b, tcn, rt, ct, a0, na, b0, nbn;
};
__device__ __forceinline__ TileCoord tile_of(const RadiusMeta& meta, int64_t bid) {
  TileCoord t;
  t.b = find_bucket(meta.blk, meta.B, bid);
  const int64_t local = bid - meta.blk[t.b];
  t.tcn = meta.tc[t.b];
  t.rt = local / t.tcn;
  t.ct = local - t.rt * t.tcn;
  t.a0 = meta.pa[t.b];
  t.na = meta.pa[t.b + 1] - t.a0;
  t.b0 = meta.pb[t.b];
  t.nbn = meta.pb[t.b + 1] - t.b0;
  return t;
}

// First i in [0, n) with a[i] >= v (n if none).
__device__ __forceinline__ int64_t lower_bound_i64(const int64_t* a, int64_t n, int64_t v) {
  int64_t lo = 0, hi = n;
  while (lo < hi) {
    const int64_t mid = lo + ((hi - lo) >> 1);
    if (a[mid] < v)
      lo = mid + 1;
    else
      hi = mid;
  }
  return lo;
}

// Canonical squared distance; all 32 lanes must call it together, all get the same value.
template <typename T>
__device__ __forceinline__ T warp_d2(const T* __restrict__ a, const T* __restrict__ b, int64_t D,
                                     int lane) {
  T acc = T(0);
  for (int64_t d = lane; d < D; d += kWarpSize) {
    const T t = a[d] - b[d];
    acc = fma(t, t, acc);
  }
  return butterfly_sum(acc, 1);
}

__device__ __forceinline__ uint64_t key_bits(float v) {
  return static_cast<uint64_t>(__float_as_uint(v));
}
__device__ __forceinline__ uint64_t key_bits(double v) {
  return static_cast<uint64_t>(__double_as_longlong(v));
}
__device__ __forceinline__ void from_bits(uint64_t k, float& v) {
  v = __uint_as_float(static_cast<unsigned>(k));
}
__device__ __forceinline__ void from_bits(uint64_t k, double& v) {
  v = __longlong_as_double(static_cast<long long>(k));
}

template <typename T>
__global__ void nonfinite_flag_kernel(const T* __restrict__ x, int64_t n,
                                      int64_t* __restrict__ flag) {
  bool bad = false;
  for (int64_t i = thread_first(); i < n; i += thread_step()) {
    const acc_t<T> v = static_cast<acc_t<T>>(x[i]);
    if (!dev_isfinite(v)) bad = true;
  }
  if (bad) *flag = 1;  // every writer stores the same value
}

// Squared norms (float), one warp per row.
__global__ void sqnorm_kernel(const float* __restrict__ x, int64_t N, int64_t D,
                              float* __restrict__ out) {
  const int lane = threadIdx.x & 31;
  for (int64_t n = warp_first(); n < N; n += warp_step()) {
    float acc = 0.f;
    for (int64_t d = lane; d < D; d += 32) acc = fmaf(x[n * D + d], x[n * D + d], acc);
    acc = butterfly_sum(acc, 1);
    if (lane == 0) out[n] = acc;
  }
}

// Tensor-core tile kernel (float). FILL = false: count pass; true: fill pass.
template <bool FILL, bool VEC4>
__global__ void __launch_bounds__(256, 2)
    radius_tc_kernel(const float* __restrict__ xa, const float* __restrict__ xb,
                     const float* __restrict__ sqa, const float* __restrict__ sqb, RadiusMeta meta,
                     int64_t D, float r2, float eps_tc, float eps_acc,
                     int* __restrict__ slot_counts, const int* __restrict__ slot_prefix,
                     const int64_t* __restrict__ hits, const int64_t* __restrict__ incl,
                     int64_t k, int64_t* __restrict__ src, int64_t* __restrict__ dst,
                     float* __restrict__ dist) {
  using namespace nvcuda;
  extern __shared__ __align__(128) unsigned char smem_raw[];
  float* As = reinterpret_cast<float*>(smem_raw);
  float* Bs = As + kRTM * kRTKP;
  float* Cs = As;  // reused after the K loop

  const int tid = threadIdx.x;
  const int lane = tid & 31;
  const int warp = tid >> 5;
  const TileCoord tile = tile_of(meta, static_cast<int64_t>(blockIdx.x));
  const int64_t b = tile.b, tcn = tile.tcn, rt = tile.rt, ct = tile.ct;
  const int64_t a0 = tile.a0, na = tile.na, b0 = tile.b0, nbn = tile.nbn;
  const int64_t row0 = rt * kRTM;
  const int64_t col0 = ct * kRTN;

  wmma::fragment<wmma::accumulator, 16, 16, 8, float> cf[2][4];
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) wmma::fill_fragment(cf[i][j], 0.f);
  const int wm = warp >> 1;  // 0..3: rows wm*32
  const int wn = warp & 1;   // 0..1: cols wn*64

  // K loop with register prefetch: the global loads of chunk c+1 are in flight while the
  // tensor cores work on chunk c (one shared buffer, two barriers per chunk).
  // Thread t loads rows r0 + RSTEP*j of both operands at columns kq (vec4: 4 floats).
  constexpr int kNL = VEC4 ? 4 : 16;              // loads per thread per operand
  constexpr int kW = VEC4 ? 4 : 1;                // floats per load
  constexpr int kCols = kRTK / kW;                // loads per row (8 or 32)
  constexpr int kRStep = 256 / kCols;             // rows between a thread's loads (32 or 8)
  const int r0 = tid / kCols;
  const int kq = (tid % kCols) * kW;
  const float* ga = xa + (a0 + row0 + r0) * D + kq;
  const float* gb = xb + (b0 + col0 + r0) * D + kq;
  const int64_t gstep = static_cast<int64_t>(kRStep) * D;
  unsigned okA = 0, okB = 0;
#pragma unroll
  for (int j = 0; j < kNL; ++j) {
    if (row0 + r0 + kRStep * j < na) okA |= 1u << j;
    if (col0 + r0 + kRStep * j < nbn) okB |= 1u << j;
  }
  float ra[kNL * kW], rb[kNL * kW];
  auto gload = [&](int64_t k0) {
    const bool kin = k0 + kq < D;  // D % 4 == 0 on the vec4 path
#pragma unroll
    for (int j = 0; j < kNL; ++j) {
      if (VEC4) {
        float4 va = make_float4(0.f, 0.f, 0.f, 0.f), vb = va;
        if (kin && ((okA >> j) & 1u)) va = *reinterpret_cast<const float4*>(ga + j * gstep + k0);
        if (kin && ((okB >> j) & 1u)) vb = *reinterpret_cast<const float4*>(gb + j * gstep + k0);
        ra[4 * j] = va.x; ra[4 * j + 1] = va.y; ra[4 * j + 2] = va.z; ra[4 * j + 3] = va.w;
        rb[4 * j] = vb.x; rb[4 * j + 1] = vb.y; rb[4 * j + 2] = vb.z; rb[4 * j + 3] = vb.w;
      } else {
        ra[j] = (kin && ((okA >> j) & 1u)) ? ga[j * gstep + k0] : 0.f;
        rb[j] = (kin && ((okB >> j) & 1u)) ? gb[j * gstep + k0] : 0.f;
      }
    }
  };
  auto sstore = [&]() {
#pragma unroll
    for (int j = 0; j < kNL; ++j) {
      const int i = r0 + kRStep * j;
#pragma unroll
      for (int t = 0; t < kW; ++t) {
        As[i * kRTKP + kq + t] = wmma::__float_to_tf32(ra[kW * j + t]);
        Bs[i * kRTKP + kq + t] = wmma::__float_to_tf32(rb[kW * j + t]);
      }
    }
  };
  if (D > 0) gload(0);
  for (int64_t k0 = 0; k0 < D; k0 += kRTK) {
    __syncthreads();  // the previous chunk's fragments have been read
    sstore();
    __syncthreads();
    if (k0 + kRTK < D) gload(k0 + kRTK);
#pragma unroll
    for (int ks = 0; ks < kRTK / 8; ++ks) {
      wmma::fragment<wmma::matrix_a, 16, 16, 8, wmma::precision::tf32, wmma::row_major> af[2];
      wmma::fragment<wmma::matrix_b, 16, 16, 8, wmma::precision::tf32, wmma::col_major> bf[4];
#pragma unroll
      for (int i = 0; i < 2; ++i)
        wmma::load_matrix_sync(af[i], As + (wm * 32 + i * 16) * kRTKP + ks * 8, kRTKP);
#pragma unroll
      for (int j = 0; j < 4; ++j)
        wmma::load_matrix_sync(bf[j], Bs + (wn * 64 + j * 16) * kRTKP + ks * 8, kRTKP);
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < 4; ++j) wmma::mma_sync(cf[i][j], af[i], bf[j], cf[i][j]);
    }
  }
  __syncthreads();
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j)
      wmma::store_matrix_sync(Cs + (wm * 32 + i * 16) * kRTCP + wn * 64 + j * 16, cf[i][j], kRTCP,
                              wmma::mem_row_major);
  __syncthreads();

  const int64_t slot0 = meta.slot[b];
  for (int i = warp; i < kRTM; i += 8) {
    const int64_t nl = row0 + i;
    if (nl >= na) break;  // uniform; rows increase with i
    const int64_t n = a0 + nl;
    const int64_t slot = slot0 + nl * tcn + ct;
    int64_t base = 0;
    if (FILL) {
      const int64_t h = hits[n];
      if (k >= 0 && h > k) continue;  // written by the select kernel
      base = incl[n] - h + slot_prefix[slot];
    }
    const float sa = sqa[n];
    int count = 0;
#pragma unroll 1
    for (int q = 0; q < kRTN / 32; ++q) {
      const int jl = q * 32 + lane;
      const int64_t ml = col0 + jl;
      const bool valid = ml < nbn;
      int cls = 0;
      if (valid) {
        const float dot = Cs[i * kRTCP + jl];
        const float sb = sqb[b0 + ml];
        const float d2a = sa + sb - 2.f * dot;
        const float marg = 2.f * (2.f * eps_tc * sqrtf(sa * sb) + eps_acc * (sa + sb + r2));
        cls = d2a < r2 - marg ? 1 : (d2a > r2 + marg ? 0 : 2);
      }
      const bool need_w = valid && (FILL ? cls != 0 : cls == 2);
      unsigned m = __ballot_sync(kFullMask, need_w);
      if (m == 0 && !FILL) {
        const unsigned hm = __ballot_sync(kFullMask, cls == 1);
        count += __popc(hm);
        continue;
      }
      float my_w = 0.f;
      while (m) {
        const int L = __ffs(m) - 1;
        m &= m - 1;
        const float w = warp_d2(xa + n * D, xb + (b0 + col0 + q * 32 + L) * D, D, lane);
        if (lane == L) my_w = w;
      }
      const bool hit = valid && (cls == 1 || (cls == 2 && my_w <= r2));
      const unsigned hm = __ballot_sync(kFullMask, hit);
      if (FILL && hit) {
        const int64_t pos = base + count + __popc(hm & ((1u << lane) - 1u));
        src[pos] = n;
        dst[pos] = b0 + ml;
        dist[pos] = sqrtf(my_w);
      }
      count += __popc(hm);
    }
    if (!FILL && lane == 0) slot_counts[slot] = count;
  }
}

// Exact scan kernel (used for double): one warp per A row, B nodes in order. Slots = rows.
template <bool FILL, typename T>
__global__ void radius_scan_kernel(const T* __restrict__ xa, const T* __restrict__ xb,
                                   RadiusMeta meta, int64_t NA, int64_t D, T r2,
                                   int* __restrict__ slot_counts,
                                   const int64_t* __restrict__ hits,
                                   const int64_t* __restrict__ incl, int64_t k,
                                   int64_t* __restrict__ src, int64_t* __restrict__ dst,
                                   T* __restrict__ dist) {
  const int lane = threadIdx.x & 31;
  for (int64_t n = warp_first(); n < NA; n += warp_step()) {
    const int64_t b = find_bucket(meta.pa, meta.B, n);
    const int64_t b0 = meta.pb[b];
    const int64_t b1 = meta.pb[b + 1];
    int64_t pos = 0;
    if (FILL) {
      const int64_t h = hits[n];
      if (k >= 0 && h > k) continue;
      pos = incl[n] - h;
    }
    int cnt = 0;
    for (int64_t m = b0; m < b1; ++m) {
      const T w = warp_d2(xa + n * D, xb + m * D, D, lane);
      if (w <= r2) {
        if (FILL && lane == 0) {
          src[pos] = n;
          dst[pos] = m;
          dist[pos] = dev_sqrt(w);
        }
        ++pos;
        ++cnt;
      }
    }
    if (!FILL && lane == 0) slot_counts[meta.slot[b] + (n - meta.pa[b])] = cnt;
  }
}

// Per A row: hits, within-row slot offsets, kept count min(hits, k).
__global__ void radius_row_kernel(const int* __restrict__ slot_counts,
                                  int* __restrict__ slot_prefix, RadiusMeta meta, int64_t NA,
                                  int64_t k, int64_t* __restrict__ hits,
                                  int64_t* __restrict__ kept) {
  for (int64_t n = thread_first(); n < NA; n += thread_step()) {
    const int64_t b = find_bucket(meta.pa, meta.B, n);
    const int64_t tcn = meta.tc[b];
    const int64_t base = meta.slot[b] + (n - meta.pa[b]) * tcn;
    int64_t run = 0;
    for (int64_t t = 0; t < tcn; ++t) {
      slot_prefix[base + t] = static_cast<int>(run);
      run += slot_counts[base + t];
    }
    hits[n] = run;
    kept[n] = (k >= 0 && run > k) ? k : run;
  }
}

// Block-wide helpers for the select kernel (blockDim.x a multiple of 32, <= 1024).
__device__ __forceinline__ int64_t block_sum_i64(int64_t v, int64_t* sh) {
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int nw = blockDim.x >> 5;
  v = butterfly_sum(v, 1);
  if (lane == 0) sh[warp] = v;
  __syncthreads();
  int64_t t = 0;
  for (int w = 0; w < nw; ++w) t += sh[w];
  __syncthreads();
  return t;
}

// Exclusive rank of pred among the block's threads (thread order); total in *total.
__device__ __forceinline__ int block_rank(bool pred, int* sh, int& total) {
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int nw = blockDim.x >> 5;
  const unsigned m = __ballot_sync(kFullMask, pred);
  if (lane == 0) sh[warp] = __popc(m);
  __syncthreads();
  int before = 0, tot = 0;
  for (int w = 0; w < nw; ++w) {
    const int c = sh[w];
    if (w < warp) before += c;
    tot += c;
  }
  __syncthreads();
  total = tot;
  return before + __popc(m & ((1u << lane) - 1u));
}

template <typename T>
__global__ void __launch_bounds__(256)
    radius_select_kernel(const T* __restrict__ xa, const T* __restrict__ xb, RadiusMeta meta,
                         int64_t NA, int64_t D, T r2, const int64_t* __restrict__ hits,
                         const int64_t* __restrict__ incl, int64_t k,
                         uint64_t* __restrict__ scratch, int64_t scratch_stride,
                         int64_t* __restrict__ src, int64_t* __restrict__ dst,
                         T* __restrict__ dist) {
  __shared__ int64_t sh64[32];
  __shared__ int sh32[32];
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int nw = blockDim.x >> 5;
  uint64_t* keys = scratch + static_cast<int64_t>(blockIdx.x) * scratch_stride;
  const uint64_t kNone = ~uint64_t{0};
  for (int64_t n = blockIdx.x; n < NA; n += gridDim.x) {
    const int64_t h = hits[n];
    if (!(h > k)) continue;  // uniform over the block
    const int64_t b = find_bucket(meta.pa, meta.B, n);
    const int64_t b0 = meta.pb[b];
    int64_t nbn = meta.pb[b + 1] - b0;
    if (nbn > scratch_stride) nbn = scratch_stride;  // never past the scratch row
    for (int64_t ml = warp; ml < nbn; ml += nw) {
      const T w = warp_d2(xa + n * D, xb + (b0 + ml) * D, D, lane);
      if (lane == 0) keys[ml] = (w <= r2) ? key_bits(w) : kNone;
    }
    __syncthreads();
    uint64_t lo = 0, hi = key_bits(r2);
    while (lo < hi) {
      const uint64_t mid = lo + ((hi - lo) >> 1);
      int64_t c = 0;
      for (int64_t j = threadIdx.x; j < nbn; j += blockDim.x) c += keys[j] <= mid ? 1 : 0;
      c = block_sum_i64(c, sh64);
      if (c >= k)
        hi = mid;
      else
        lo = mid + 1;
    }
    const uint64_t thr = lo;
    int64_t less = 0;
    for (int64_t j = threadIdx.x; j < nbn; j += blockDim.x) less += keys[j] < thr ? 1 : 0;
    less = block_sum_i64(less, sh64);
    const int64_t need = k - less;
    const int64_t out0 = incl[n] - k;
    int64_t run_eq = 0, run_out = 0;
    for (int64_t j0 = 0; j0 < nbn; j0 += blockDim.x) {
      const int64_t j = j0 + threadIdx.x;
      const uint64_t key = j < nbn ? keys[j] : kNone;
      const bool lt = key < thr;
      const bool eq = key == thr && key != kNone;
      int tot_eq, tot_keep;
      const int r_eq = block_rank(eq, sh32, tot_eq);
      const bool keep = lt || (eq && run_eq + r_eq < need);
      const int r_keep = block_rank(keep, sh32, tot_keep);
      if (keep) {
        const int64_t pos = out0 + run_out + r_keep;
        T w;
        from_bits(key, w);
        src[pos] = n;
        dst[pos] = b0 + j;
        dist[pos] = dev_sqrt(w);
      }
      run_eq += tot_eq;
      run_out += tot_keep;
    }
    __syncthreads();  // keys are rewritten for the next row
  }
}

// Gradient of the edge distances w.r.t. one side's points, one warp per point n of that side
// ("self"): gx[n] = sum over n's edges e of g[e] / dist[e] * (x_self[n] - x_other[other[e]])
// (0 for dist[e] == 0, the reference's subgradient), edges in the order of keys (the sorted
// self ids): for xa the edges themselves (sorted by src, order = nullptr), for xb the edges
// sorted by dst, e = order[i]. Out-of-range entries are skipped.
template <typename scalar_t>
__global__ void radius_backward_side_kernel(const scalar_t* __restrict__ g,
                                            const scalar_t* __restrict__ x_self,
                                            const scalar_t* __restrict__ x_other,
                                            const int64_t* __restrict__ keys,
                                            const int64_t* __restrict__ order,
                                            const int64_t* __restrict__ other,
                                            const scalar_t* __restrict__ dist,
                                            scalar_t* __restrict__ gx, int64_t N_self,
                                            int64_t N_other, int64_t E, int64_t D) {
  using acc = acc_t<scalar_t>;
  const int lane = threadIdx.x & 31;
  for (int64_t n = warp_first(); n < N_self; n += warp_step()) {
    const int64_t lo = lower_bound_i64(keys, E, n);
    const int64_t hi = lower_bound_i64(keys, E, n + 1);
    for (int64_t d0 = 0; d0 < D; d0 += 32) {
      const int64_t d = d0 + lane;
      const acc xv = d < D ? static_cast<acc>(x_self[n * D + d]) : acc(0);
      acc sum = acc(0);
      for (int64_t i = lo; i < hi; ++i) {
        const int64_t e = order != nullptr ? order[i] : i;
        if (e < 0 || e >= E) continue;
        const int64_t m = other[e];
        const acc de = static_cast<acc>(dist[e]);
        if (m < 0 || m >= N_other || de == acc(0)) continue;
        const acc coef = static_cast<acc>(g[e]) / de;
        if (d < D) sum += coef * (xv - static_cast<acc>(x_other[m * D + d]));
      }
      if (d < D) gx[n * D + d] = static_cast<scalar_t>(sum);
    }
  }
}

}  // namespace cuda
}  // namespace eswn_ops
