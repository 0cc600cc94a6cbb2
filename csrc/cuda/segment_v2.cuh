// v2 forward kernels of segment_max, linear_segment_max and segment_softmax (opt-in with
// ESWN_SEG_VARIANT=v2; the default v1 kernels are in segment_max.cuh, linear_segment_max.cuh,
// segment_softmax.cuh and are unchanged; every backward kernel is v1).
//
// DESIGN
//  * Work split (no cross-warp merge). Warp w of the grid owns the segments whose first
//    position lies in [w*T, (w+1)*T): segments [f(w), f(w+1)) with f(w) = the smallest s in
//    [0, S] with st(s) >= w*T (st(s) = ptr[s] clamped into [0, E]), f(0) = 0, f(nw) = S. f is
//    found by a 16-ary search on ptr by each half of the warp (lanes 0-15 for f(w), 16-31 for
//    f(w+1); the same code for the same key in both neighbouring warps, so the two agree even
//    when ptr is not monotone, and every segment is owned by at least one warp). T (a multiple
//    of 64, >= 256) depends on E and the SM count only (ESWN_SEG_V2_ROWS_PER_WARP overrides it,
//    for tests); results do not depend on T.
//  * Batches. The warp walks its segments in order, holding 32 offsets st(base .. base+31) in
//    registers (one per lane; reloaded every ~31 segments). A batch is the longest run of
//    consecutive whole segments (at most 31) with monotone offsets whose rows fit kRows = 64
//    positions. A segment longer than kRows (or a non-monotone ptr step, which is an empty
//    segment by seg_bounds) is handled on its own by the "long" path (below).
//  * Pipeline. Per warp a 3-slot ring: while batch i is reduced from shared memory, the rows of
//    batch i+1 are in flight (cp.async, 16-byte chunks when C*sizeof % 16 == 0 and x is 16-byte
//    aligned, element chunks otherwise, into a 2-slot row buffer) and the perm slice of batch
//    i+2 is in flight (cp.async into a 3-slot ring). cp.async holds no registers, so a warp has
//    ~3-4 KB of gathers in flight on top of its occupancy; no block-level barrier (except the
//    weight load of linear_segment_max).
//  * Reduction in a batch: one lane per (segment, channel) pair scans that segment's rows of
//    the batch in ascending position from shared memory.
//      - max / argmax: strict "better" (NaN beats a number, the first NaN stays, otherwise a
//        strictly larger value), i.e. the first maximum in segment order, exactly v1's total
//        order: out and arg are bit-identical to v1. Empty segment: 0 / -1.
//      - linear_segment_max: first each lane computes y = bias + sum_k x[row,k] * w[c,k] for its
//        row(s) of the batch (fma in ascending k from the bias, as v1, so y equals v1's bits;
//        weight^T and bias in shared memory, read with uniform 16-byte loads) and writes y over
//        its own x row in shared memory; then the pair scan as segment_max. Bit-identical to v1.
//      - softmax: the pair lane does max (nan_max), shift = max if finite else 0, then
//        den = sum of exp(x - shift) sequentially in ascending segment position (each exp is
//        stored), then exp/den or (x - shift) - log(den) written in place; a coalesced row pass
//        stores the batch. Same formulas and NaN / inf behaviour as v1; only the summation order
//        of den differs from v1 (v1: 32/G lane slots sum position-strided, then an xor butterfly).
//  * Long segments (> kRows rows): segment_max and segment_softmax run v1's warp-per-segment
//    code for that segment (same order, so the same bits as v1 there); linear_segment_max
//    computes 32 rows at a time (one lane per row, x read from global memory), then a
//    reduce-scatter butterfly over the lanes (arg_better, a total order) and an ascending merge
//    with the running result.
//  SUMMATION ORDER of segment_softmax v2 (deterministic, independent of T and of the device):
//    segments of <= 64 rows: one lane per channel, ascending position, starting from 0;
//    longer segments: v1's order.
//  Index handling: 64-bit positions, rows and addresses; int32 only for offsets inside a batch
//    (< 64). ptr / perm may be int32 or int64; perm entries outside [0, E) are skipped (as v1);
//    a non-monotone ptr never causes an out-of-bounds access (each segment is computed over its
//    seg_bounds range; a segment may then be written by two warps with the same values).
//  Scope (host side, else v1): float32 and float64; segment_max / segment_softmax with
//    2 <= C and C * sizeof <= 128 bytes; linear_segment_max with Cin, Cmid <= 32 (float32) or
//    <= 16 (float64). float16 / bfloat16, wider rows and C = 1 use v1.
//
// PERFORMANCE PREDICTION (made before the first GPU run; H100 SXM, E = 4,194,304, C = 16, fp32,
// 32 rows per segment, S = 131,072; %copy as in benchmarks/RESULTS.md). Measured on the H100,
// 2026-12-21 (src / perm where both ran): segment_max 0.146 / 0.220 ms, linear_segment_max src
// 0.240 ms, segment_softmax 0.345 / 0.545 ms (v1 faster for softmax: see segment_ops.cu):
//    segment_max src           ~0.13-0.15 ms (65-75%)   v1 0.183 ms
//    segment_max perm          ~0.17-0.21 ms (52-64%)   v1 0.268 ms
//    linear_segment_max src    ~0.15-0.19 ms (52-65%)   v1 1.22 ms
//    linear_segment_max perm   ~0.19-0.24 ms (46-58%)   v1 1.48 ms
//    segment_softmax src       ~0.24-0.28 ms (64-75%)   v1 0.300 ms
//    segment_softmax perm      ~0.31-0.38 ms (50-61%)   v1 0.497 ms
//  Resources (nvcc 13.0, sm_90, ptxas -v; no spills, no stack in any v2 kernel): segment_max
//  float 76 (VEC 1) / 94 (VEC 4) registers, softmax 68 / 91, linear float CM 16: 96 / 119,
//  CM 32: 130 / 136, double 80-176. Shared memory per 4-warp block at C = 16 float32 with an
//  int64 perm: 40.8 KB (segment_max / softmax: 5 blocks = 20 warps per SM), 50.0 KB
//  (linear_segment_max 16 x 16: 4 blocks = 16 warps per SM); __launch_bounds__ match these.
//  Reasoning: occupancy is set by shared memory (~10-12 KB per warp: 16-20 warps per SM), each
//  warp keeps one 64-row batch (~3 KB) plus a perm slice in flight through cp.async while it
//  reduces the previous one, i.e. ~50-70 KB per SM in flight vs ~20 KB for v1 (whose x loads
//  stall behind ptr -> perm -> x latency chains per segment). The perm variants remain bound
//  by random 64-byte gathers (and scattered 64-byte writes for softmax), as
//  segment_mean_gather (perm, 51%) suggests. linear_segment_max issues ~0.08 ms of FMA + LDS
//  work per SM, which overlaps the loads. Risks: smem bank conflicts in the pair scan, the
//  per-warp search at start (~5 dependent L2 loads), batches of 1-2 segments leaving lanes idle
//  in the scan.
#pragma once

#include "async_copy.cuh"
#include "linear_segment_max.cuh"
#include "segment_max.cuh"
#include "segment_softmax.cuh"

namespace eswn_ops {
namespace cuda {
namespace v2 {

constexpr int kWarps = 4;              // warps per block (each warp is an independent worker)
constexpr int kThreads = kWarps * 32;
constexpr int kRows = 64;              // rows per batch at most
constexpr int kMaxSegs = 31;           // segments per batch at most (one chunk of 32 offsets)
constexpr int kRing = 3;               // batch descriptors / perm slices in flight
constexpr int kXBufs = 2;              // row buffers

// ------------------------------------------------------------------ shared memory per warp
__host__ __device__ inline size_t align16(size_t b) { return (b + 15) & ~static_cast<size_t>(15); }

struct Batch {
  int64_t s0;  // first segment
  int64_t b0;  // first position
  int k;       // segments (>= 1)
  int n;       // rows (<= kRows)
};

template <typename scalar_t, typename perm_t>
__host__ __device__ inline size_t warp_smem_bytes(int CS) {
  return align16(sizeof(scalar_t) * kXBufs * kRows * static_cast<size_t>(CS)) +
         align16(sizeof(perm_t) * kRing * kRows) + align16(sizeof(int) * kRing * 32) +
         align16(sizeof(Batch) * kRing);
}

template <typename scalar_t, typename perm_t>
struct WarpSmem {
  scalar_t* xb;  // kXBufs x kRows x CS
  perm_t* pb;    // kRing x kRows
  int* offs;     // kRing x 32
  Batch* desc;   // kRing
  __device__ scalar_t* x_slot(int i, int CS) const { return xb + (i & 1) * kRows * CS; }
  __device__ perm_t* p_slot(int r) const { return pb + r * kRows; }
  __device__ int* o_slot(int r) const { return offs + r * 32; }
};

template <typename scalar_t, typename perm_t>
__device__ WarpSmem<scalar_t, perm_t> carve(unsigned char* base, int CS) {
  WarpSmem<scalar_t, perm_t> m;
  m.xb = reinterpret_cast<scalar_t*>(base);
  base += align16(sizeof(scalar_t) * kXBufs * kRows * static_cast<size_t>(CS));
  m.pb = reinterpret_cast<perm_t*>(base);
  base += align16(sizeof(perm_t) * kRing * kRows);
  m.offs = reinterpret_cast<int*>(base);
  base += align16(sizeof(int) * kRing * 32);
  m.desc = reinterpret_cast<Batch*>(base);
  return m;
}

// ------------------------------------------------------------------ ownership and batches
template <typename ptr_t>
__device__ __forceinline__ int64_t st_at(const ptr_t* __restrict__ ptr, int64_t s, int64_t E) {
  const int64_t a = static_cast<int64_t>(ptr[s]);
  return a < 0 ? 0 : (a > E ? E : a);
}

// Probe j of 16 over [lo, lo + n): lo + floor(j * n / 16), without overflow.
__device__ __forceinline__ int64_t probe16(int64_t lo, int64_t n, int j) {
  return lo + (n >> 4) * j + (((n & 15) * j) >> 4);
}

// f(w) and f(w+1) of the header comment. Lanes 0-15 search key w*T, lanes 16-31 key (w+1)*T.
template <typename ptr_t>
__device__ void warp_owned_range(const ptr_t* __restrict__ ptr, int64_t S, int64_t E, int64_t T,
                                 int64_t w, int64_t nw, int lane, int64_t& f0, int64_t& f1) {
  const int h = lane >> 4;
  const int j = lane & 15;
  const int64_t key = (w + h) * T;
  int64_t lo = 0, hi = S;  // the answer lies in [lo, hi]; s = S is the sentinel
  while (__any_sync(kFullMask, lo < hi)) {
    const bool act = lo < hi;
    const int64_t n = hi - lo;
    const int64_t p = probe16(lo, n, j);  // < hi
    const bool pred = act && st_at(ptr, p, E) >= key;
    const unsigned b = (__ballot_sync(kFullMask, pred) >> (h << 4)) & 0xffffu;
    if (act) {
      if (b & 1u) {
        hi = lo;
      } else if (b == 0u) {
        lo = probe16(lo, n, 15) + 1;
      } else {
        const int k = __ffs(static_cast<int>(b)) - 1;  // first true probe, k >= 1
        const int64_t pk = probe16(lo, n, k);
        lo = probe16(lo, n, k - 1) + 1;
        hi = pk;
      }
    }
  }
  f0 = __shfl_sync(kFullMask, lo, 0);
  f1 = __shfl_sync(kFullMask, lo, 16);
  if (w == 0) f0 = 0;
  if (w + 1 >= nw) f1 = S;
}

template <typename ptr_t>
struct Cursor {
  const ptr_t* ptr;
  int64_t S, E, s_end;
  int64_t cur;   // next segment to process
  int64_t base;  // first segment of the offset chunk
  int64_t v;     // this lane's st(base + lane) (E past S)
  __device__ void load(int64_t b, int lane) {
    base = b;
    const int64_t s = b + lane;
    v = s <= S ? st_at(ptr, s, E) : E;
  }
};

// Forms the next batch (true) or reports the warp's range exhausted (false). Writes the k + 1
// batch-relative offsets to offs and the descriptor to *desc (visible to the warp on return).
// Segments that cannot join a batch (longer than kRows, or empty through a non-monotone ptr
// step) go to special(s, lo, hi) on the way, in order.
template <typename ptr_t, typename Special>
__device__ __forceinline__ bool form_batch(Cursor<ptr_t>& cu, int lane, int* offs, Batch* desc,
                                           Special&& special) {
  while (cu.cur < cu.s_end) {
    const int j0 = static_cast<int>(cu.cur - cu.base);  // in [0, 31]
    if (j0 >= kMaxSegs) {
      cu.load(cu.cur, lane);
      continue;
    }
    const int64_t vn = __shfl_down_sync(kFullMask, cu.v, 1);
    const int64_t b0 = __shfl_sync(kFullMask, cu.v, j0);
    const bool ok = lane >= j0 && lane < kMaxSegs && cu.base + lane < cu.s_end && vn >= cu.v &&
                    vn - b0 <= kRows;
    const unsigned m = __ballot_sync(kFullMask, ok) >> j0;
    const int k = __ffs(static_cast<int>(~m)) - 1;  // leading run of ok segments from cur
    if (k == 0) {
      const int64_t nx = __shfl_sync(kFullMask, cu.v, j0 + 1);
      special(cu.cur, b0, nx > b0 ? nx : b0);
      ++cu.cur;
      continue;
    }
    if (j0 + k == kMaxSegs && j0 > 0 && cu.base + kMaxSegs < cu.s_end) {
      cu.load(cu.cur, lane);  // the batch hit the chunk end: retry with the chunk at cur
      continue;
    }
    const int64_t be = __shfl_sync(kFullMask, cu.v, j0 + k);
    if (lane >= j0 && lane <= j0 + k) offs[lane - j0] = static_cast<int>(cu.v - b0);
    if (lane == 0) {
      desc->s0 = cu.cur;
      desc->b0 = b0;
      desc->k = k;
      desc->n = static_cast<int>(be - b0);
    }
    cu.cur += k;
    __syncwarp();
    return true;
  }
  return false;
}

template <typename perm_t>
__device__ __forceinline__ void issue_perm(bool valid, const Batch& b,
                                           const perm_t* __restrict__ perm, perm_t* pb, int lane) {
  if (valid && perm != nullptr) {
    for (int t = lane; t < b.n; t += 32)
      cp_async<static_cast<int>(sizeof(perm_t))>(pb + t, perm + b.b0 + t);
  }
  cp_async_commit();
}

template <typename perm_t>
__device__ __forceinline__ bool perm_row_ok(const perm_t* pb, int r, int64_t E) {
  const int64_t v = static_cast<int64_t>(pb[r]);
  return v >= 0 && v < E;
}

// The calling lane's share of the (row, chunk) pairs of batch b, NQ chunks per row (NQ <= 32),
// 32 pairs per step in the order i * NQ + q (coalesced in global and shared memory); each step
// moves the lane by 32 / NQ rows and 32 % NQ chunks, so the loop has no division.
// f(i, q, row): batch row i, chunk q, source row (b.b0 + i, or its perm entry from pb; -1 when
// that entry is out of range).
template <typename perm_t, typename F>
__device__ __forceinline__ void for_each_row_chunk(const Batch& b, int NQ,
                                                   const perm_t* __restrict__ perm,
                                                   const perm_t* pb, int64_t E, int lane,
                                                   F&& f) {
  const int total = b.n * NQ;
  const int di = 32 / NQ, dq = 32 - di * NQ;
  int i = lane / NQ, q = lane - (lane / NQ) * NQ;
  for (int t = lane; t < total; t += 32) {
    int64_t row = b.b0 + i;
    if (perm != nullptr) {
      const int64_t r = static_cast<int64_t>(pb[i]);
      row = (r >= 0 && r < E) ? r : int64_t{-1};
    }
    f(i, q, row);
    i += di;
    q += dq;
    if (q >= NQ) {
      q -= NQ;
      ++i;
    }
  }
}

// The calling lane's share of the (segment, channel) pairs of a batch of k segments, C <= 32
// channels, the same walk: f(j, c) for segment b.s0 + j, channel c.
template <typename F>
__device__ __forceinline__ void for_each_pair(int k, int C, int lane, F&& f) {
  const int pairs = k * C;
  const int dj = 32 / C, dc = 32 - dj * C;
  int j = lane / C;
  int c = lane - j * C;
  for (int q = lane; q < pairs; q += 32) {
    f(j, c);
    j += dj;
    c += dc;
    if (c >= C) {
      c -= C;
      ++j;
    }
  }
}

// Copies the rows of batch b (row length L elements, VEC elements per chunk, L % VEC == 0,
// L / VEC <= 32) into xb (row stride CS). Returns (warp-uniform) whether every row is valid.
template <typename scalar_t, typename perm_t, int VEC>
__device__ __forceinline__ bool issue_rows(bool valid, const Batch& b,
                                           const scalar_t* __restrict__ x,
                                           const perm_t* __restrict__ perm, const perm_t* pb,
                                           int64_t E, int L, int CS, scalar_t* xb, int lane) {
  bool bad = false;
  if (valid) {
    for_each_row_chunk(b, L / VEC, perm, pb, E, lane, [&](int i, int q, int64_t row) {
      if (row >= 0)
        cp_async<static_cast<int>(VEC * sizeof(scalar_t))>(xb + i * CS + q * VEC,
                                                            x + row * L + q * VEC);
      else
        bad = true;
    });
  }
  cp_async_commit();
  return !__any_sync(kFullMask, bad);
}

// The per-warp pipeline (header comment). Op provides issue(valid, b, pb, xb, lane) -> bool
// (commits one cp.async group), compute(b, offs, pb, xb, all_valid, lane) and
// special(s, lo, hi, lane). Batch descriptors live in shared memory (registers are the limit).
template <typename ptr_t, typename scalar_t, typename perm_t, typename Op>
__device__ __forceinline__ void run_pipeline(Op& op, Cursor<ptr_t>& cu,
                                             const WarpSmem<scalar_t, perm_t>& sm,
                                             const perm_t* __restrict__ perm, int CS, int lane) {
  auto special = [&](int64_t s, int64_t lo, int64_t hi) { op.special(s, lo, hi, lane); };
  bool v0 = form_batch(cu, lane, sm.o_slot(0), sm.desc + 0, special);
  issue_perm(v0, sm.desc[0], perm, sm.p_slot(0), lane);
  bool v1 = v0 && form_batch(cu, lane, sm.o_slot(1), sm.desc + 1, special);
  issue_perm(v1, sm.desc[1], perm, sm.p_slot(1), lane);
  cp_async_wait<1>();  // perm slice of batch 0
  __syncwarp();
  bool a0 = op.issue(v0, sm.desc[0], sm.p_slot(0), sm.x_slot(0, CS), lane);
  int r0 = 0;  // ring slot of batch it
  for (int it = 0; v0; ++it) {
    const int r1 = r0 == kRing - 1 ? 0 : r0 + 1;
    const int r2 = r1 == kRing - 1 ? 0 : r1 + 1;
    // pending groups here: perm(it+1), rows(it)
    const bool v2 = v1 && form_batch(cu, lane, sm.o_slot(r2), sm.desc + r2, special);
    issue_perm(v2, sm.desc[r2], perm, sm.p_slot(r2), lane);
    cp_async_wait<2>();  // perm(it+1) done; rows(it), perm(it+2) may be pending
    __syncwarp();
    const bool a1 = op.issue(v1, sm.desc[r1], sm.p_slot(r1), sm.x_slot(it + 1, CS), lane);
    cp_async_wait<2>();  // rows(it) done; perm(it+2), rows(it+1) may be pending
    __syncwarp();
    op.compute(sm.desc[r0], sm.o_slot(r0), sm.p_slot(r0), sm.x_slot(it, CS), a0, lane);
    __syncwarp();  // slot r0 and row buffer it&1 are reused by the next iteration
    v0 = v1;
    a0 = a1;
    v1 = v2;
    r0 = r1;
  }
  cp_async_wait<0>();
}

// Strictly better in segment order (the later candidate v replaces the kept one only if v is
// NaN and the kept one is not, or v is strictly larger): the sequential form of arg_better.
template <typename T>
__device__ __forceinline__ bool seq_better(T v, T best) {
  return v > best || (is_nan(v) && !is_nan(best));
}

// Pair scan for max / argmax over the batch rows in shared memory (row stride CS, C channels,
// C <= 32), writing out / arg of the batch's segments.
template <typename scalar_t, typename perm_t>
__device__ __forceinline__ void batch_argmax(const Batch& b, const int* offs, const perm_t* pb,
                                             const scalar_t* xb, int CS, int C, bool all_valid,
                                             const perm_t* __restrict__ perm, int64_t E,
                                             scalar_t* __restrict__ out,
                                             int64_t* __restrict__ arg, int lane) {
  for_each_pair(b.k, C, lane, [&](int j, int c) {
    const int ra = offs[j], rb = offs[j + 1];
    scalar_t best = scalar_t(0);
    int br = -1;
    if (all_valid) {
      if (ra < rb) {
        best = xb[ra * CS + c];
        br = ra;
#pragma unroll 4
        for (int r = ra + 1; r < rb; ++r) {
          const scalar_t v = xb[r * CS + c];
          if (seq_better(v, best)) {
            best = v;
            br = r;
          }
        }
      }
    } else {
      for (int r = ra; r < rb; ++r) {
        if (!perm_row_ok(pb, r, E)) continue;
        const scalar_t v = xb[r * CS + c];
        if (br < 0 || seq_better(v, best)) {
          best = v;
          br = r;
        }
      }
    }
    const int64_t o = (b.s0 + j) * C + c;
    out[o] = br >= 0 ? best : scalar_t(0);
    arg[o] = br < 0 ? int64_t{-1}
                    : (perm != nullptr ? static_cast<int64_t>(pb[br]) : b.b0 + br);
  });
}

// The calling warp's part of a v2 kernel: its shared-memory region (warp-th of those after
// base), its owned position range and first offsets chunk, then the pipeline.
template <typename scalar_t, typename ptr_t, typename perm_t, typename Op>
__device__ __forceinline__ void run_warp(Op& op, unsigned char* base, const ptr_t* ptr,
                                         const perm_t* perm, int64_t S, int64_t E, int64_t T,
                                         int64_t nw, int CS) {
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int64_t w = static_cast<int64_t>(blockIdx.x) * kWarps + warp;
  if (w >= nw) return;
  const auto sm = carve<scalar_t, perm_t>(
      base + static_cast<size_t>(warp) * warp_smem_bytes<scalar_t, perm_t>(CS), CS);
  Cursor<ptr_t> cu;
  cu.ptr = ptr;
  cu.S = S;
  cu.E = E;
  warp_owned_range(ptr, S, E, T, w, nw, lane, cu.cur, cu.s_end);
  cu.load(cu.cur, lane);
  run_pipeline(op, cu, sm, perm, CS, lane);
}

// ------------------------------------------------------------------ long paths
// Segments too long for one shared batch take v1's per-segment loops (segment_max_one,
// segment_softmax_one) with the whole warp.

// ------------------------------------------------------------------ segment_max v2
template <typename scalar_t, typename perm_t, int VEC>
struct MaxOp {
  const scalar_t* x;
  const perm_t* perm;
  scalar_t* out;
  int64_t* arg;
  int64_t E;
  int C, CS, G;
  __device__ bool issue(bool valid, const Batch& b, const perm_t* pb, scalar_t* xb,
                        int lane) const {
    return issue_rows<scalar_t, perm_t, VEC>(valid, b, x, perm, pb, E, C, CS, xb, lane);
  }
  __device__ void compute(const Batch& b, const int* offs, const perm_t* pb, scalar_t* xb,
                          bool all_valid, int lane) const {
    batch_argmax(b, offs, pb, xb, CS, C, all_valid, perm, E, out, arg, lane);
  }
  __device__ void special(int64_t s, int64_t lo, int64_t hi, int lane) const {
    segment_max_one<scalar_t, perm_t, VEC>(x, perm, out, arg, s, lo, hi, E, C, G, lane);
  }
};

// Blocks per SM that shared memory allows for the common row sizes (C <= 16 float32: ~40 KB per
// block; float64 rows: ~70 KB), used as the register bound.
template <typename scalar_t>
constexpr int seg_min_blocks() {
  return sizeof(scalar_t) == 4 ? 5 : 3;
}

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC>
__global__ void __launch_bounds__(kThreads, seg_min_blocks<scalar_t>())
    segment_max_v2_kernel(const scalar_t* __restrict__ x, const ptr_t* __restrict__ ptr,
                          const perm_t* __restrict__ perm, scalar_t* __restrict__ out,
                          int64_t* __restrict__ arg, int64_t S, int64_t E, int C, int CS, int G,
                          int64_t T, int64_t nw) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  MaxOp<scalar_t, perm_t, VEC> op{x, perm, out, arg, E, C, CS, G};
  run_warp<scalar_t>(op, smem_raw, ptr, perm, S, E, T, nw, CS);
}

// ------------------------------------------------------------------ segment_softmax v2
template <typename scalar_t, typename perm_t, int VEC>
struct SoftmaxOp {
  const scalar_t* x;
  const perm_t* perm;
  scalar_t* out;
  int64_t E;
  int C, CS, G;
  bool log_mode;
  __device__ bool issue(bool valid, const Batch& b, const perm_t* pb, scalar_t* xb,
                        int lane) const {
    return issue_rows<scalar_t, perm_t, VEC>(valid, b, x, perm, pb, E, C, CS, xb, lane);
  }
  __device__ void compute(const Batch& b, const int* offs, const perm_t* pb, scalar_t* xb,
                          bool all_valid, int lane) const {
    using acc = acc_t<scalar_t>;
    for_each_pair(b.k, C, lane, [&](int j, int c) {
      const int ra = offs[j], rb = offs[j + 1];
      acc m = -std::numeric_limits<acc>::infinity();
#pragma unroll 4
      for (int r = ra; r < rb; ++r)
        if (all_valid || perm_row_ok(pb, r, E))
          m = nan_max(m, static_cast<acc>(xb[r * CS + c]));
      const acc shift = dev_isfinite(m) ? m : acc(0);
      acc den = acc(0);
      for (int r = ra; r < rb; ++r) {
        if (!(all_valid || perm_row_ok(pb, r, E))) continue;
        const acc e = dev_exp(static_cast<acc>(xb[r * CS + c]) - shift);
        den += e;
        if (!log_mode) xb[r * CS + c] = static_cast<scalar_t>(e);
      }
      if (log_mode) {
        const acc lden = dev_log(den);
#pragma unroll 4
        for (int r = ra; r < rb; ++r)
          if (all_valid || perm_row_ok(pb, r, E))
            xb[r * CS + c] =
                static_cast<scalar_t>((static_cast<acc>(xb[r * CS + c]) - shift) - lden);
      } else {
#pragma unroll 4
        for (int r = ra; r < rb; ++r)
          if (all_valid || perm_row_ok(pb, r, E))
            xb[r * CS + c] = static_cast<scalar_t>(static_cast<acc>(xb[r * CS + c]) / den);
      }
    });
    __syncwarp();
    // store the batch rows (coalesced chunks, the walk of issue_rows)
    for_each_row_chunk(b, C / VEC, perm, pb, E, lane, [&](int i, int q, int64_t row) {
      if (row >= 0)
        store_vec<scalar_t, VEC>(out + row * C + q * VEC,
                                 load_vec<scalar_t, VEC>(xb + i * CS + q * VEC));
    });
  }
  __device__ void special(int64_t s, int64_t lo, int64_t hi, int lane) const {
    (void)s;
    segment_softmax_one<scalar_t, perm_t, VEC>(x, perm, out, lo, hi, E, C, G, log_mode, lane);
  }
};

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC>
__global__ void __launch_bounds__(kThreads, seg_min_blocks<scalar_t>())
    segment_softmax_v2_kernel(const scalar_t* __restrict__ x, const ptr_t* __restrict__ ptr,
                              const perm_t* __restrict__ perm, scalar_t* __restrict__ out,
                              int64_t S, int64_t E, int C, int CS, int G, int64_t T, int64_t nw,
                              bool log_mode) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  SoftmaxOp<scalar_t, perm_t, VEC> op{x, perm, out, E, C, CS, G, log_mode};
  run_warp<scalar_t>(op, smem_raw, ptr, perm, S, E, T, nw, CS);
}

// ------------------------------------------------------------------ linear_segment_max v2
template <int N>
struct Log2 {
  static constexpr int value = 1 + Log2<N / 2>::value;
};
template <>
struct Log2<1> {
  static constexpr int value = 0;
};

// Reduce-scatter of CM (power of two, <= 32) (value, lane) candidates over the warp: afterwards
// lane l holds in v[0], p[0] the best of channel l >> (5 - log2 CM) over all 32 lanes (the halving
// steps of v1's ESWN_RS_STEP, then xor merges of the lanes holding the same channel).
template <typename T, int CM, int HALF, int OFF>
struct ReduceScatter {
  __device__ __forceinline__ static void run(T (&v)[CM], int (&p)[CM], int lane) {
    const bool up = (lane & OFF) != 0;
#pragma unroll
    for (int j = 0; j < HALF; ++j) {
      const T sv = up ? v[j] : v[j + HALF];
      const int sp = up ? p[j] : p[j + HALF];
      T kv = up ? v[j + HALF] : v[j];
      int kp = up ? p[j + HALF] : p[j];
      const T rv = __shfl_xor_sync(kFullMask, sv, OFF);
      const int rp = __shfl_xor_sync(kFullMask, sp, OFF);
      if (arg_better(rv, rp, kv, kp)) {
        kv = rv;
        kp = rp;
      }
      v[j] = kv;
      p[j] = kp;
    }
    ReduceScatter<T, CM, HALF / 2, OFF / 2>::run(v, p, lane);
  }
};
template <typename T, int CM, int OFF>
struct ReduceScatter<T, CM, 0, OFF> {
  __device__ __forceinline__ static void run(T (&v)[CM], int (&p)[CM], int lane) {
    (void)lane;
#pragma unroll
    for (int off = OFF; off >= 1; off >>= 1) {
      const T rv = __shfl_xor_sync(kFullMask, v[0], off);
      const int rp = __shfl_xor_sync(kFullMask, p[0], off);
      if (arg_better(rv, rp, v[0], p[0])) {
        v[0] = rv;
        p[0] = rp;
      }
    }
  }
};

template <typename T, int CM>
__device__ __forceinline__ void reduce_scatter(T (&v)[CM], int (&p)[CM], int lane) {
  ReduceScatter<T, CM, CM / 2, 16>::run(v, p, lane);
}

// y[c] = bias[c] + sum_k x[k] * wT[k][c] with fma in ascending k (v1's order). x is read with
// VEC-element loads (shared or global memory), wT (Cin x CM, shared) with 16-byte loads.
template <typename acc, int CM, int VEC, int NR>
__device__ __forceinline__ void linear_rows(const acc* const (&xr)[NR], int Cin, const acc* wT,
                                            const acc* bsh, acc (&y)[NR][CM]) {
  constexpr int WV = 16 / static_cast<int>(sizeof(acc));
#pragma unroll
  for (int c4 = 0; c4 < CM / WV; ++c4) {
    const Vec<acc, WV> bv = load_vec<acc, WV>(bsh + c4 * WV);
#pragma unroll
    for (int r = 0; r < NR; ++r)
#pragma unroll
      for (int e = 0; e < WV; ++e) y[r][c4 * WV + e] = bv.v[e];
  }
#pragma unroll 2
  for (int k0 = 0; k0 < Cin; k0 += VEC) {
    Vec<acc, VEC> xv[NR];
#pragma unroll
    for (int r = 0; r < NR; ++r) xv[r] = load_vec<acc, VEC>(xr[r] + k0);
#pragma unroll
    for (int e = 0; e < VEC; ++e) {
      const acc* wk = wT + (k0 + e) * CM;
#pragma unroll
      for (int c4 = 0; c4 < CM / WV; ++c4) {
        const Vec<acc, WV> wv = load_vec<acc, WV>(wk + c4 * WV);
#pragma unroll
        for (int r = 0; r < NR; ++r)
#pragma unroll
          for (int f = 0; f < WV; ++f)
            y[r][c4 * WV + f] = fma(xv[r].v[e], wv.v[f], y[r][c4 * WV + f]);
      }
    }
  }
}

// linear_segment_max for a segment longer than a batch: 32 rows per step (one lane per row, x
// from global memory), reduce-scatter over the lanes, merge with the running result (earlier
// positions win ties).
template <typename scalar_t, typename perm_t, int VEC, int CM>
__device__ __forceinline__ void linear_segment_max_long(
    const scalar_t* __restrict__ x, const perm_t* __restrict__ perm, const acc_t<scalar_t>* wT,
    const acc_t<scalar_t>* bsh, scalar_t* __restrict__ out, int64_t* __restrict__ arg, int64_t E,
    int Cin, int Cmid, int64_t s, int64_t lo, int64_t hi, int lane) {
  using acc = acc_t<scalar_t>;
  constexpr int SH = 5 - Log2<CM>::value;
  acc cv = acc(0);
  int64_t cp = -1;
  for (int64_t t0 = lo; t0 < hi; t0 += 32) {
    const int64_t p = t0 + lane;
    const int64_t row = p < hi ? row_of(perm, p, E) : int64_t{-1};
    acc y[1][CM];
    const acc* xr[1] = {row >= 0 ? x + row * Cin : x};
    linear_rows<acc, CM, VEC, 1>(xr, row >= 0 ? Cin : 0, wT, bsh, y);
    int pos[CM];
#pragma unroll
    for (int c = 0; c < CM; ++c) pos[c] = row >= 0 ? lane : -1;
    reduce_scatter<acc, CM>(y[0], pos, lane);
    const int64_t candp = pos[0] >= 0 ? t0 + pos[0] : int64_t{-1};
    if (arg_better(y[0][0], candp, cv, cp)) {
      cv = y[0][0];
      cp = candp;
    }
  }
  const int ch = lane >> SH;
  if ((lane & ((1 << SH) - 1)) == 0 && ch < Cmid) {
    out[s * Cmid + ch] = cp >= 0 ? static_cast<scalar_t>(cv) : scalar_t(0);
    arg[s * Cmid + ch] = cp >= 0 ? row_of(perm, cp, E) : int64_t{-1};
  }
}

template <typename scalar_t, typename perm_t, int VEC, int CM>
struct LinearOp {
  using acc = acc_t<scalar_t>;
  static_assert(std::is_same<acc, scalar_t>::value, "v2 linear_segment_max: float / double only");
  static constexpr bool kDual = (sizeof(acc) == 4 && CM <= 16);
  const scalar_t* x;
  const perm_t* perm;
  const acc* wT;
  const acc* bsh;
  scalar_t* out;
  int64_t* arg;
  int64_t E;
  int Cin, Cmid, CS;

  __device__ bool issue(bool valid, const Batch& b, const perm_t* pb, scalar_t* xb,
                        int lane) const {
    return issue_rows<scalar_t, perm_t, VEC>(valid, b, x, perm, pb, E, Cin, CS, xb, lane);
  }

  // y of one smem row written over that row (the lane's own row: no other lane reads it).
  template <int NR>
  __device__ __forceinline__ void rows_to_y(scalar_t* const (&rows)[NR],
                                            const bool (&ok)[NR]) const {
    const acc* xr[NR];
#pragma unroll
    for (int r = 0; r < NR; ++r) xr[r] = rows[r];
    acc y[NR][CM];
    linear_rows<acc, CM, VEC, NR>(xr, Cin, wT, bsh, y);
#pragma unroll
    for (int r = 0; r < NR; ++r) {
      if (!ok[r]) continue;
      if constexpr (VEC > 1) {
        constexpr int WV = 16 / static_cast<int>(sizeof(acc));
#pragma unroll
        for (int c4 = 0; c4 < CM / WV; ++c4) {
          Vec<acc, WV> o;
#pragma unroll
          for (int f = 0; f < WV; ++f) o.v[f] = y[r][c4 * WV + f];
          store_vec<acc, WV>(rows[r] + c4 * WV, o);
        }
      } else {
#pragma unroll
        for (int c = 0; c < CM; ++c) rows[r][c] = y[r][c];
      }
    }
  }

  __device__ void compute(const Batch& b, const int* offs, const perm_t* pb, scalar_t* xb,
                          bool all_valid, int lane) const {
    const int n = b.n;
    auto ok_row = [&](int r) {
      return r < n && (all_valid || perm_row_ok(pb, r, E));
    };
    const bool okA = ok_row(lane);
    const bool okB = ok_row(lane + 32);
    if (kDual && n > 32) {
      scalar_t* const rows[2] = {xb + lane * CS, xb + (lane + 32) * CS};
      const bool ok[2] = {okA, okB};
      rows_to_y<2>(rows, ok);
    } else {
      if (okA) {
        scalar_t* const rows[1] = {xb + lane * CS};
        const bool ok[1] = {true};
        rows_to_y<1>(rows, ok);
      }
      if (okB) {
        scalar_t* const rows[1] = {xb + (lane + 32) * CS};
        const bool ok[1] = {true};
        rows_to_y<1>(rows, ok);
      }
    }
    __syncwarp();
    batch_argmax(b, offs, pb, xb, CS, Cmid, all_valid, perm, E, out, arg, lane);
  }

  __device__ void special(int64_t s, int64_t lo, int64_t hi, int lane) const {
    linear_segment_max_long<scalar_t, perm_t, VEC, CM>(x, perm, wT, bsh, out, arg, E, Cin, Cmid,
                                                       s, lo, hi, lane);
  }
};

// Shared memory: wT (Cin x CM) | bias (CM) | per-warp regions.
template <typename scalar_t>
__host__ __device__ inline size_t linear_v2_weight_bytes(int Cin, int CM) {
  return align16(sizeof(scalar_t) * (static_cast<size_t>(Cin) * CM + CM));
}

// Shared memory per block (Cin = Cmid = 16 float32: ~49 KB; Cmid 32: ~75 KB; float64 ~80 KB)
// bounds the blocks per SM: 4 / 3 / 2; the register bound follows.
template <typename scalar_t, int CM>
constexpr int linear_min_blocks() {
  return sizeof(scalar_t) == 4 ? (CM <= 16 ? 4 : 3) : 2;
}

template <typename scalar_t, typename ptr_t, typename perm_t, int VEC, int CM>
__global__ void __launch_bounds__(kThreads, (linear_min_blocks<scalar_t, CM>()))
    linear_segment_max_v2_kernel(const scalar_t* __restrict__ x,
                                 const scalar_t* __restrict__ weight,
                                 const scalar_t* __restrict__ bias,
                                 const ptr_t* __restrict__ ptr, const perm_t* __restrict__ perm,
                                 scalar_t* __restrict__ out, int64_t* __restrict__ arg, int64_t S,
                                 int64_t E, int Cin, int Cmid, int CS, int64_t T, int64_t nw) {
  using acc = acc_t<scalar_t>;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  acc* wT = reinterpret_cast<acc*>(smem_raw);
  acc* bsh = wT + static_cast<int64_t>(Cin) * CM;
  for (int i = threadIdx.x; i < Cin * CM; i += blockDim.x) {
    const int k = i / CM;
    const int c = i - k * CM;
    wT[i] = c < Cmid ? static_cast<acc>(weight[static_cast<int64_t>(c) * Cin + k]) : acc(0);
  }
  for (int c = threadIdx.x; c < CM; c += blockDim.x)
    bsh[c] = c < Cmid ? static_cast<acc>(bias[c]) : acc(0);
  __syncthreads();
  LinearOp<scalar_t, perm_t, VEC, CM> op{x, perm, wT, bsh, out, arg, E, Cin, Cmid, CS};
  run_warp<scalar_t>(op, smem_raw + linear_v2_weight_bytes<scalar_t>(Cin, CM), ptr, perm, S, E,
                     T, nw, CS);
}

// ------------------------------------------------------------------ host helpers
struct Grid {
  int64_t T;   // nominal positions per warp
  int64_t nw;  // warps
  unsigned blocks;
};

// T = E / (40 warps per SM) rounded up to a multiple of 64, in [256, 65536] (at least 256 so that
// a warp's range spans several batches even for small E); t_override > 0 replaces it (testing:
// results do not depend on T).
inline Grid grid_for_rows(int64_t E, int64_t t_override) {
  int64_t T;
  if (t_override > 0) {
    T = t_override;
  } else {
    const int sms = at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
    T = ceil_div(E, static_cast<int64_t>(sms > 0 ? sms : 1) * 40);
    if (T < 256) T = 256;
  }
  T = ceil_div(T, 64) * 64;
  if (T > (int64_t{1} << 16)) T = int64_t{1} << 16;
  Grid g;
  g.T = T;
  g.nw = ceil_div(E, T);
  if (g.nw < 1) g.nw = 1;
  g.blocks = static_cast<unsigned>(ceil_div(g.nw, kWarps));
  return g;
}

}  // namespace v2
}  // namespace cuda
}  // namespace eswn_ops
