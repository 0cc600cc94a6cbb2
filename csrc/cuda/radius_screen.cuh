// radius_edges, float path, variant "new" (default; ESWN_RADIUS_VARIANT=old selects the WMMA
// two-pass kernels of radius_edges.cuh). The algorithm, the margin and the performance
// prediction are described at the top of radius_edges.cuh; this file holds the kernels.
//
// Pieces (all float; fp16 / bf16 are upcast to float before):
//   lane_d2            one thread computes the canonical warp_d2 value bit for bit
//   sqnorm_flag_kernel squared norms + the non-finite flag, one read of the features
//   radius_screen_kernel<FILL=false>  one screen pass over 128 x 128 tiles: cp.async 3-stage
//                      pipeline, raw mma.sync m16n8k8 TF32 (warp tile 64 x 64), classification
//                      from the accumulator registers, band recheck with lane_d2, per-slot hit
//                      counts and (for the rows the bitmask budget covers) the hit bitmask
//   radius_row_inplace_kernel  per-row hits / kept, slot counts -> within-row slot offsets
//   radius_mask_fill_kernel    rows covered by the bitmask: warp per row, read the bits, write
//                      the edges in ascending dst with dist = sqrt(warp_d2), the warp computing
//                      4 edges' distances at a time (coalesced B rows, A row in registers)
//   radius_screen_kernel<FILL=true>   rows past the bitmask budget: the identical screen again
//                      (same code, same tile, same instruction order, so the same decisions),
//                      writing their edges
#pragma once

#include "async_copy.cuh"
#include "radius_edges.cuh"

namespace eswn_ops {
namespace cuda {

constexpr float kScreenFltMax = 3.40282347e+38f;  // FLT_MAX

constexpr int kSBM = 128;                 // A rows per tile (= kRTM: the slot layout is shared)
constexpr int kSBN = 128;                 // B columns per tile (= kRTN)
constexpr int kSBK = 32;                  // K chunk per pipeline stage
constexpr int kSStages = 3;               // cp.async stages
constexpr int kSStride = kSBK + 4;        // padded row stride in floats (144 B: ldmatrix and
                                          // cp.async are bank-conflict free)
constexpr int kSThreads = 128;            // 4 warps: 2 (rows) x 2 (columns), warp tile 64 x 64
constexpr int kSStageFloats = (kSBM + kSBN) * kSStride;
constexpr size_t kScreenSmem = static_cast<size_t>(kSStages) * kSStageFloats * sizeof(float);
constexpr int kSWords = kSBN / 32;        // bitmask words per (row, column tile) slot
static_assert(kSBM == kRTM && kSBN == kRTN, "the new and old kernels share the slot layout");
static_assert(kSWords == 4, "a slot's bitmask is one uint4");
static_assert(2 * kSBM * kSWords * sizeof(uint32_t) <= kScreenSmem, "epilogue words fit");

// Screen constants (host-computed, see radius_edges.cuh): marg = cd*|a|*|b| + cl*(sa+sb+r2)
// + cab1*(|a|+|b|) + cab0.
struct ScreenConsts {
  float r2;
  float cd;
  float cl;
  float cab1;
  float k0;  // cl * r2 + cab0
};

// ---- PTX helpers (sm_80+) ----------------------------------------------------------------

// Four 8x8 b16 matrices = four 8-row x 4-float tiles; lane l gives the row address of matrix
// l/8 and receives element (row l/4, float l%4) of each.
__device__ __forceinline__ void ldsm_x4(uint32_t addr, uint32_t& r0, uint32_t& r1, uint32_t& r2,
                                        uint32_t& r3) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
               : "r"(addr)
               : "memory");
}

// D = A (16x8, row) * B (8x8, col) + D, fp32 accumulate.
__device__ __forceinline__ void mma_tf32(float (&d)[4], const uint32_t (&a)[4], uint32_t b0,
                                         uint32_t b1) {
  asm("mma.sync.aligned.m16n8k8.row.col.f32.tf32.tf32.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};\n"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// ---- canonical distance, one thread ------------------------------------------------------

// Bit for bit the value warp_d2<float>(a, b, D, .) returns: warp_d2's lane l sums
// d = l, l+32, ... with fma in ascending d, then butterfly_sum adds across xor offsets
// 1, 2, 4, 8, 16. After offset o, lanes l and l^o hold the same value v_l + v_{l^o}
// (fp32 addition is commutative), so the result is the fixed pairwise tree below. The
// intrinsics keep the compiler from contracting or reassociating anything.
template <bool VEC4>
__device__ __forceinline__ float lane_d2(const float* __restrict__ a, const float* __restrict__ b,
                                         int64_t D) {
  float p[32];
#pragma unroll
  for (int l = 0; l < 32; ++l) p[l] = 0.f;
  for (int64_t d0 = 0; d0 < D; d0 += 32) {
    if (VEC4) {  // D % 4 == 0 and 16-byte aligned rows: a float4 is wholly in or out of [0, D)
#pragma unroll
      for (int c = 0; c < 8; ++c) {
        if (d0 + 4 * c < D) {
          const float4 va = __ldg(reinterpret_cast<const float4*>(a + d0 + 4 * c));
          const float4 vb = __ldg(reinterpret_cast<const float4*>(b + d0 + 4 * c));
          float t;
          t = __fsub_rn(va.x, vb.x);
          p[4 * c + 0] = __fmaf_rn(t, t, p[4 * c + 0]);
          t = __fsub_rn(va.y, vb.y);
          p[4 * c + 1] = __fmaf_rn(t, t, p[4 * c + 1]);
          t = __fsub_rn(va.z, vb.z);
          p[4 * c + 2] = __fmaf_rn(t, t, p[4 * c + 2]);
          t = __fsub_rn(va.w, vb.w);
          p[4 * c + 3] = __fmaf_rn(t, t, p[4 * c + 3]);
        }
      }
    } else {
#pragma unroll
      for (int l = 0; l < 32; ++l) {
        if (d0 + l < D) {
          const float t = __fsub_rn(__ldg(a + d0 + l), __ldg(b + d0 + l));
          p[l] = __fmaf_rn(t, t, p[l]);
        }
      }
    }
  }
#pragma unroll
  for (int o = 1; o < 32; o <<= 1)
#pragma unroll
    for (int l = 0; l < 32; l += 2 * o) p[l] = __fadd_rn(p[l], p[l + o]);
  return p[0];
}

// ---- squared norms + non-finite flag -------------------------------------------------------

// One warp per row (same arithmetic as sqnorm_kernel); *flag = 1 if any element is NaN / inf.
__global__ void sqnorm_flag_kernel(const float* __restrict__ x, int64_t N, int64_t D,
                                   float* __restrict__ out, int64_t* __restrict__ flag) {
  const int lane = threadIdx.x & 31;
  bool bad = false;
  for (int64_t n = warp_first(); n < N; n += warp_step()) {
    float acc = 0.f;
    for (int64_t d = lane; d < D; d += 32) {
      const float v = x[n * D + d];
      if (!isfinite(v)) bad = true;
      acc = __fmaf_rn(v, v, acc);
    }
    acc = butterfly_sum(acc, 1);
    if (lane == 0) out[n] = acc;
  }
  if (bad) *flag = 1;  // every writer stores the same value
}

// ---- the screen ---------------------------------------------------------------------------

// FILL = false: write slot_counts for every slot of the tile and, for rows n < n_cov, the
// 4-word hit bitmask of each slot (mask word 4*slot + q, bit i <-> column col0 + 32 q + i).
// FILL = true: rows n >= n_cov of the tile (and hits <= k when k >= 0) write their edges;
// launched over blocks blk_begin.. only.
template <bool FILL, bool VEC4>
__global__ void __launch_bounds__(kSThreads, 2)
    radius_screen_kernel(const float* __restrict__ xa, const float* __restrict__ xb,
                         const float* __restrict__ sqa, const float* __restrict__ sqb,
                         RadiusMeta meta, int64_t D, ScreenConsts sc, int64_t n_cov,
                         int64_t blk_begin, int* __restrict__ slot_counts,
                         uint32_t* __restrict__ mask, const int* __restrict__ slot_prefix,
                         const int64_t* __restrict__ hits, const int64_t* __restrict__ incl,
                         int64_t k, int64_t* __restrict__ src, int64_t* __restrict__ dst,
                         float* __restrict__ dist) {
  extern __shared__ __align__(128) float smem[];
  const int tid = threadIdx.x;
  const int lane = tid & 31;
  const int warp = tid >> 5;
  const int g = lane >> 2;   // mma groupID
  const int t = lane & 3;    // mma threadID_in_group
  const int wm = warp >> 1;  // 0..1: tile rows 64 wm ..
  const int wn = warp & 1;   // 0..1: tile columns 64 wn ..

  const int64_t bid = blk_begin + static_cast<int64_t>(blockIdx.x);
  const TileCoord tile = tile_of(meta, bid);
  const int64_t b = tile.b, tcn = tile.tcn, rt = tile.rt, ct = tile.ct;
  const int64_t a0 = tile.a0, na = tile.na, b0 = tile.b0, nbn = tile.nbn;
  const int64_t row0 = rt * kSBM;
  const int64_t col0 = ct * kSBN;

  // ---------------- main loop: acc = A_tile . B_tile^T over all of D ----------------
  // The operands go to the tensor cores as raw fp32 bits: mma .tf32 uses the top 19 bits
  // (truncation), or rounds, or keeps them; the margin allows |err| < 2^-10 |x| per operand,
  // which covers all three.
  float acc[4][8][4];
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 8; ++j)
#pragma unroll
      for (int r = 0; r < 4; ++r) acc[i][j][r] = 0.f;

  const uint32_t sbase = smem_addr(smem);
  constexpr uint32_t kStageBytes = kSStageFloats * sizeof(float);
  constexpr uint32_t kBOff = kSBM * kSStride * sizeof(float);  // B rows after the A rows

  // cp.async assignment. VEC4: 16-byte chunk (row, kq) with row = cr + 16 p (p < 8),
  // kq = 4 (tid % 8). Scalar: float (row, kq) with row = cr + 4 p (p < 32), kq = tid % 32.
  // Global offsets are 32-bit, relative to the tile's first row (128 D < 2^31: host check);
  // a copy outside the tile's rows or past D reads nothing (src-size 0) from offset 0.
  constexpr int kCPR = VEC4 ? kSBK / 4 : kSBK;  // copies per row
  constexpr int kRStep = kSThreads / kCPR;      // rows between a thread's copies
  constexpr int kNP = kSBM / kRStep;            // copies per thread per operand
  constexpr uint32_t kCB = VEC4 ? 16u : 4u;     // bytes per copy
  static_assert(kNP <= 32, "validity bits");
  const int cr = tid / kCPR;
  const int kq = (tid % kCPR) * (VEC4 ? 4 : 1);
  uint32_t okA = 0, okB = 0;
#pragma unroll
  for (int p = 0; p < kNP; ++p) {
    if (row0 + cr + kRStep * p < na) okA |= 1u << p;
    if (col0 + cr + kRStep * p < nbn) okB |= 1u << p;
  }
  const float* __restrict__ tA = xa + (a0 + row0) * D;
  const float* __restrict__ tB = xb + (b0 + col0) * D;
  const uint32_t Du = static_cast<uint32_t>(D);
  const uint32_t goff = static_cast<uint32_t>(cr) * Du + static_cast<uint32_t>(kq);
  const uint32_t gstep = static_cast<uint32_t>(kRStep) * Du;
  const uint32_t sdst = static_cast<uint32_t>((cr * kSStride + kq) * sizeof(float));
  constexpr uint32_t kSStep = kRStep * kSStride * sizeof(float);

  // Copies p in [P0, P1) of chunk k0 into stage `stage`.
  auto load_part = [&](int stage, uint32_t k0, int P0, int P1) {
    const bool kin = k0 + static_cast<uint32_t>(kq) < Du;
    const uint32_t s = sbase + stage * kStageBytes + sdst;
    const uint32_t o = goff + k0;
#pragma unroll(VEC4 ? kNP : 4)
    for (int p = P0; p < P1; ++p) {
      const bool va = kin && ((okA >> p) & 1u);
      const bool vb = kin && ((okB >> p) & 1u);
      const uint32_t oa = va ? o + p * gstep : 0u;
      const uint32_t ob = vb ? o + p * gstep : 0u;
      if (VEC4) {
        cp_async16(s + p * kSStep, tA + oa, va ? kCB : 0u);
        cp_async16(s + kBOff + p * kSStep, tB + ob, vb ? kCB : 0u);
      } else {
        cp_async4(s + p * kSStep, tA + oa, va ? kCB : 0u);
        cp_async4(s + kBOff + p * kSStep, tB + ob, vb ? kCB : 0u);
      }
    }
  };
  auto load_stage = [&](int stage, uint32_t k0) { load_part(stage, k0, 0, kNP); };

  // ldmatrix lane offsets. A (x4 per 16-row tile i): matrix q = lane/8 holds rows
  // (q & 1) * 8 + lane % 8, floats (q >> 1) * 4 .. +3  ->  a0..a3 of m16n8k8.
  // B (x4 per pair of 8-column tiles): matrix q holds columns (q >> 1) * 8 + lane % 8,
  // floats (q & 1) * 4 .. +3  ->  b0, b1 of tile 2jj, b0, b1 of tile 2jj + 1.
  const uint32_t offA = static_cast<uint32_t>(
      ((wm * 64 + (lane & 7) + ((lane >> 3) & 1) * 8) * kSStride + (lane >> 4) * 4) *
      sizeof(float));
  const uint32_t offB =
      kBOff + static_cast<uint32_t>(
                  ((wn * 64 + (lane & 7) + (lane >> 4) * 8) * kSStride + ((lane >> 3) & 1) * 4) *
                  sizeof(float));
  constexpr uint32_t k16Rows = 16 * kSStride * sizeof(float);

  // One k-step (8 of D) of the warp's 64 x 64 tile: 8 ldmatrix.x4, 32 mma.
  auto kstep = [&](uint32_t st, int ks) {
    uint32_t af[4][4], bf[8][2];
#pragma unroll
    for (int i = 0; i < 4; ++i)
      ldsm_x4(st + offA + i * k16Rows + ks * 32, af[i][0], af[i][1], af[i][2], af[i][3]);
#pragma unroll
    for (int jj = 0; jj < 4; ++jj)
      ldsm_x4(st + offB + jj * k16Rows + ks * 32, bf[2 * jj][0], bf[2 * jj][1],
              bf[2 * jj + 1][0], bf[2 * jj + 1][1]);
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int j = 0; j < 8; ++j) mma_tf32(acc[i][j], af[i], bf[j][0], bf[j][1]);
  };

  const int nk = static_cast<int>((D + kSBK - 1) / kSBK);
#pragma unroll
  for (int s = 0; s < kSStages - 1; ++s) {
    if (s < nk) load_stage(s, static_cast<uint32_t>(s * kSBK));
    cp_async_commit();
  }
  for (int kc = 0; kc < nk; ++kc) {
    cp_async_wait<kSStages - 2>();  // this thread's copies of chunk kc have landed
    __syncthreads();                // everyone's have; everyone is done with chunk kc - 1
    const int kn = kc + kSStages - 1;  // refill the stage chunk kc - 1 used
    const uint32_t st = sbase + (kc % kSStages) * kStageBytes;
    const int kleft = static_cast<int>(D - static_cast<int64_t>(kc) * kSBK);
    if (kleft >= kSBK) {
      // the refill's copies go out a quarter after each k-step
      constexpr int kKS = kSBK / 8;
      const bool refill = kn < nk;
      const int sn = kn % kSStages;
      const uint32_t kn0 = static_cast<uint32_t>(kn * kSBK);
#pragma unroll
      for (int ks = 0; ks < kKS; ++ks) {
        kstep(st, ks);
        if (refill) load_part(sn, kn0, ks * kNP / kKS, (ks + 1) * kNP / kKS);
      }
    } else {  // the last, partial chunk (zero-filled past D); kn >= nk: no refill
      const int nks = (kleft + 7) / 8;
#pragma unroll 1
      for (int ks = 0; ks < nks; ++ks) kstep(st, ks);
    }
    cp_async_commit();
  }
  cp_async_wait<0>();
  __syncthreads();  // the stages are free: the epilogue words alias stage 0

  uint32_t* hit_s = reinterpret_cast<uint32_t*>(smem);  // [128][4]
  uint32_t* band_s = hit_s + kSBM * kSWords;            // [128][4]

  // ---------------- classification from the registers ----------------
  // acc[i][j][r]: tile row 64 wm + 16 i + g + 8 (r >> 1), column 64 wn + 8 j + 2 t + (r & 1),
  // i.e. word 2 wn + (j >> 2), bit 8 (j & 3) + 2 t + (r & 1) of that row.
  {
    float csb[16], cnb[16], ckb[16];
    uint32_t colok[2] = {0u, 0u};
#pragma unroll
    for (int j = 0; j < 8; ++j)
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int q = 2 * j + e;
        const int64_t ml = col0 + wn * 64 + 8 * j + 2 * t + e;
        float sb = 0.f;
        if (ml < nbn) {
          sb = sqb[b0 + ml];
          colok[j >> 2] |= 1u << (8 * (j & 3) + 2 * t + e);
        }
        const float nb = __fsqrt_rn(sb);
        csb[q] = sb;
        cnb[q] = nb;
        ckb[q] = __fmaf_rn(sc.cl, sb, __fmul_rn(sc.cab1, nb));
      }
    // the quad's four lanes together hold every column of the two words
#pragma unroll
    for (int w = 0; w < 2; ++w) {
      colok[w] |= __shfl_xor_sync(kFullMask, colok[w], 1);
      colok[w] |= __shfl_xor_sync(kFullMask, colok[w], 2);
    }
    const bool r2_inf = isinf(sc.r2);
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const int rl = wm * 64 + 16 * i + g + 8 * h;
        const int64_t nl = row0 + rl;
        const float sa = nl < na ? sqa[a0 + nl] : 0.f;
        const float nra = __fsqrt_rn(sa);
        const float pda = __fmul_rn(sc.cd, nra);
        const float ka = __fadd_rn(__fmaf_rn(sc.cl, sa, __fmul_rn(sc.cab1, nra)), sc.k0);
        const float sar = __fsub_rn(sa, sc.r2);
        uint32_t hw[2] = {0u, 0u}, bw[2] = {0u, 0u};
#pragma unroll
        for (int j = 0; j < 8; ++j)
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            const int q = 2 * j + e;
            const float dot = acc[i][j][2 * h + e];
            // ev ~ d2 - r2, marg bounds its error. NaN or +-inf in ev (a norm sum or the
            // accumulator overflowing fp32 while marg stays finite) -> band: decided exactly.
            // r = inf: every pair is a hit (finite inputs; lane_d2 <= inf), no band.
            const float ev = __fmaf_rn(-2.f, dot, __fadd_rn(sar, csb[q]));
            const float marg = __fmaf_rn(pda, cnb[q], __fadd_rn(ka, ckb[q]));
            const bool clear = r2_inf || (fabsf(ev) > marg && fabsf(ev) <= kScreenFltMax);
            const bool hit = r2_inf || ev < 0.f;
            const uint32_t bit = 1u << (8 * (j & 3) + 2 * t + e);
            if (clear && hit) hw[j >> 2] |= bit;
            if (!clear) bw[j >> 2] |= bit;
          }
#pragma unroll
        for (int w = 0; w < 2; ++w) {
          hw[w] |= __shfl_xor_sync(kFullMask, hw[w], 1);
          hw[w] |= __shfl_xor_sync(kFullMask, hw[w], 2);
          bw[w] |= __shfl_xor_sync(kFullMask, bw[w], 1);
          bw[w] |= __shfl_xor_sync(kFullMask, bw[w], 2);
        }
        if (t == 0) {
#pragma unroll
          for (int w = 0; w < 2; ++w) {
            hit_s[rl * kSWords + 2 * wn + w] = hw[w] & colok[w];
            band_s[rl * kSWords + 2 * wn + w] = bw[w] & colok[w];
          }
        }
      }
  }
  __syncthreads();

  // ---------------- band: exact canonical distance, lane l takes columns 32 q + l ----------
  constexpr int kWarps = kSThreads / 32;
  for (int rl = warp; rl < kSBM; rl += kWarps) {
    const int64_t nl = row0 + rl;
    if (nl >= na) break;  // uniform; rows increase with rl
    const int64_t n = a0 + nl;
    if (FILL) {
      if (n < n_cov) continue;
      if (k >= 0 && hits[n] > k) continue;
    }
    const uint4 bv = *reinterpret_cast<const uint4*>(band_s + rl * kSWords);
    if ((bv.x | bv.y | bv.z | bv.w) == 0) continue;  // uniform
#pragma unroll 1
    for (int q = 0; q < kSWords; ++q) {
      const uint32_t bq = band_s[rl * kSWords + q];
      if (bq == 0) continue;  // uniform
      bool hit = false;
      if ((bq >> lane) & 1u) {  // band bits are only set for columns < nbn
        const int64_t m = b0 + col0 + 32 * q + lane;
        hit = lane_d2<VEC4>(xa + n * D, xb + m * D, D) <= sc.r2;
      }
      const uint32_t res = __ballot_sync(kFullMask, hit);
      if (lane == 0) hit_s[rl * kSWords + q] |= res;  // only this warp touches row rl here
    }
  }
  __syncthreads();

  const int64_t slot0 = meta.slot[b];
  if (!FILL) {
    static_assert(kSThreads >= kSBM, "one thread per tile row");
    if (tid < kSBM) {
      const int rl = tid;
      const int64_t nl = row0 + rl;
      if (nl < na) {
        const uint4 wv = *reinterpret_cast<const uint4*>(hit_s + rl * kSWords);
        const int64_t slot = slot0 + nl * tcn + ct;
        slot_counts[slot] = __popc(wv.x) + __popc(wv.y) + __popc(wv.z) + __popc(wv.w);
        if (a0 + nl < n_cov) reinterpret_cast<uint4*>(mask)[slot] = wv;
      }
    }
  } else {
    for (int rl = warp; rl < kSBM; rl += kWarps) {
      const int64_t nl = row0 + rl;
      if (nl >= na) break;
      const int64_t n = a0 + nl;
      if (n < n_cov) continue;
      const int64_t h = hits[n];
      if (k >= 0 && h > k) continue;  // written by the select kernel
      const int64_t slot = slot0 + nl * tcn + ct;
      const int64_t base = incl[n] - h + slot_prefix[slot];
      int before = 0;
#pragma unroll 1
      for (int q = 0; q < kSWords; ++q) {
        const uint32_t wq = hit_s[rl * kSWords + q];
        if ((wq >> lane) & 1u) {
          const int64_t pos = base + before + __popc(wq & ((1u << lane) - 1u));
          const int64_t m = b0 + col0 + 32 * q + lane;
          const float w = lane_d2<VEC4>(xa + n * D, xb + m * D, D);
          src[pos] = n;
          dst[pos] = m;
          dist[pos] = __fsqrt_rn(w);
        }
        before += __popc(wq);
      }
    }
  }
}

// ---- between the passes --------------------------------------------------------------------

// Per A row (one warp, lanes over its slots, coalesced): hits = sum of its slot counts,
// kept = min(hits, k); the counts are replaced in place by their exclusive within-row prefix
// (the slot offsets the FILL screen needs).
__global__ void radius_row_inplace_kernel(int* __restrict__ slot_cp, RadiusMeta meta, int64_t NA,
                                          int64_t k, int64_t* __restrict__ hits,
                                          int64_t* __restrict__ kept) {
  const int lane = threadIdx.x & 31;
  for (int64_t n = warp_first(); n < NA; n += warp_step()) {
    const int64_t b = find_bucket(meta.pa, meta.B, n);
    const int64_t tcn = meta.tc[b];
    int* row = slot_cp + meta.slot[b] + (n - meta.pa[b]) * tcn;
    int64_t run = 0;
    for (int64_t s0 = 0; s0 < tcn; s0 += 32) {
      const bool in = s0 + lane < tcn;
      const int c = in ? row[s0 + lane] : 0;
      int inc = c;
#pragma unroll
      for (int o = 1; o < 32; o <<= 1) {
        const int v = __shfl_up_sync(kFullMask, inc, o);
        if (lane >= o) inc += v;
      }
      if (in) row[s0 + lane] = static_cast<int>(run) + inc - c;
      run += __shfl_sync(kFullMask, inc, 31);
    }
    if (lane == 0) {
      hits[n] = run;
      kept[n] = (k >= 0 && run > k) ? k : run;
    }
  }
}

// ---- fill from the bitmask -----------------------------------------------------------------

constexpr int kMFWarps = 8;
constexpr int kMFK = 8;  // 32-float chunks of the A row a lane keeps in registers: D <= 256

// Why the edges' distances are computed by the warp together, not one edge per lane: the
// first version gave each edge to one lane (lane_d2), which streamed its own 960-byte B row
// with float4 loads while the 31 other lanes streamed 31 other rows, so every warp load touched
// 32 cache lines (L1 wavefront bound), and every lane re-read the A row: 245 us of GPU time on
// the H100 at the benchmark size (B = 8, N = M = 4096, D = 240, 1.05 M edges), against ~20 us
// to write the 21 MB of output. Now the warp takes 4 edges per step (4 independent rows in
// flight), reads each B row coalesced, keeps the lane's A values in registers for the whole
// row (D <= 32 kMFK; larger D reloads them from L1 per step), and does warp_d2's own
// arithmetic: canonical lane c (of 32) sums d = c, c+32, ... with fma in ascending d, then the
// xor tree 1, 2, 4, 8, 16, with lane_d2's intrinsics (nothing contracted or reassociated).
// Elements past D are loaded as 0 on both sides: fma(0, 0, p) = p for the p >= +0 of a sum of
// squares (no flush to zero in this build), so no chain needs a branch and the bits are
// lane_d2's. Predicted at the benchmark size (not measured): ~45-60 us, bound by L1 (1 GB of B
// rows: 30 sectors, ~11.5 line accesses per edge as every other 960-byte row straddles lines)
// and by issue (VEC4 SASS: 116 instructions per 4-edge step, ~35 per edge with the row's word
// scan), assuming the 8 warps of a block (8 consecutive rows, the same ~32 B rows) share those
// rows in L1, so that L2 sees ~1/8 of the 1 GB. Measured (H100, 2026-12-21): 148.6 us, the
// case of that assumption failing; next: stage a block's B rows in shared memory.

// v = *p where ok, else v = zeros (ldg*_or0) or v unchanged (ldg4_if): predicated
// ld.global.nc, no branch. With __ldg under an `if` the compiler gave each load its own block,
// recomputed the row address in each and issued the loads one after another. The VEC4 resident
// path uses ldg4_if on registers zeroed once per kernel: a lane's predicates there depend only
// on D and the lane, so a register it never loads stays 0 (the zero fill cost 2 movs per float4
// per step). Read-only data: no memory clobber needed.
__device__ __forceinline__ float4 ldg4_or0(const float4* p, bool ok) {
  float4 v;
  asm("{\n\t.reg .pred q;\n\tsetp.ne.b32 q, %5, 0;\n\t"
      "mov.b32 %0, 0;\n\tmov.b32 %1, 0;\n\tmov.b32 %2, 0;\n\tmov.b32 %3, 0;\n\t"
      "@q ld.global.nc.v4.f32 {%0, %1, %2, %3}, [%4];\n\t}"
      : "=f"(v.x), "=f"(v.y), "=f"(v.z), "=f"(v.w)
      : "l"(p), "r"(static_cast<int>(ok)));
  return v;
}
__device__ __forceinline__ void ldg4_if(float4& v, const float4* p, bool ok) {
  asm("{\n\t.reg .pred q;\n\tsetp.ne.b32 q, %5, 0;\n\t"
      "@q ld.global.nc.v4.f32 {%0, %1, %2, %3}, [%4];\n\t}"
      : "+f"(v.x), "+f"(v.y), "+f"(v.z), "+f"(v.w)
      : "l"(p), "r"(static_cast<int>(ok)));
}
__device__ __forceinline__ float ldg_or0(const float* p, bool ok) {
  float v;
  asm("{\n\t.reg .pred q;\n\tsetp.ne.b32 q, %2, 0;\n\tmov.b32 %0, 0;\n\t"
      "@q ld.global.nc.f32 %0, [%1];\n\t}"
      : "=f"(v)
      : "l"(p), "r"(static_cast<int>(ok)));
  return v;
}

// VEC4 (D % 4 == 0, 16-byte aligned rows): 8 lanes per edge, 4 edges per step. Lane q = lane % 8
// of group lane / 8 does the work of canonical lanes 4q .. 4q+3: the float4 at d = 32 j + 4 q
// holds their j-th elements, so a group reads 128 contiguous bytes of its B row per load (a warp
// load: 4 rows x 128 B) and a lane's A values take 4 kMFK registers. Tree: xor 1 and 2 inside
// the lane, 4, 8, 16 as lane xor 1, 2, 4 (within the group); after each level the two lanes of
// a pair hold the same sum (fp32 addition is commutative), as in warp_d2.

// v[j] = the float4 at row + 32 j where 32 j < rem, else 0 (KEEP: unchanged); row = B or A
// row + c0 + 4 q, rem = D - c0 - 4 q. One base pointer: the loads take immediate offsets.
template <bool KEEP = false>
__device__ __forceinline__ void mf_load4(const float* __restrict__ row, int rem,
                                         float4 (&v)[kMFK]) {
  const float4* r4 = reinterpret_cast<const float4*>(row);
#pragma unroll
  for (int j = 0; j < kMFK; ++j) {
    if constexpr (KEEP)
      ldg4_if(v[j], r4 + 8 * j, 32 * j < rem);
    else
      v[j] = ldg4_or0(r4 + 8 * j, 32 * j < rem);
  }
}

__device__ __forceinline__ void mf_acc4(const float4 (&a)[kMFK], const float4 (&b)[kMFK],
                                        float (&p)[4]) {
#pragma unroll
  for (int j = 0; j < kMFK; ++j) {
    float t;
    t = __fsub_rn(a[j].x, b[j].x);
    p[0] = __fmaf_rn(t, t, p[0]);
    t = __fsub_rn(a[j].y, b[j].y);
    p[1] = __fmaf_rn(t, t, p[1]);
    t = __fsub_rn(a[j].z, b[j].z);
    p[2] = __fmaf_rn(t, t, p[2]);
    t = __fsub_rn(a[j].w, b[j].w);
    p[3] = __fmaf_rn(t, t, p[3]);
  }
}

// warp_d2 of the group's edge (B row brow), in the group's 8 lanes. resident: ar holds the
// lane's A values (D <= 32 kMFK) and bv the zeros of the elements the lane never loads; else
// ar and bv are the scratch for each 32 kMFK chunk.
__device__ __forceinline__ float mf_d2_vec4(const float* __restrict__ arow,
                                            const float* __restrict__ brow, int D, int q,
                                            bool resident, float4 (&ar)[kMFK],
                                            float4 (&bv)[kMFK]) {
  float p[4] = {0.f, 0.f, 0.f, 0.f};
  if (resident) {
    mf_load4<true>(brow + 4 * q, D - 4 * q, bv);
    mf_acc4(ar, bv, p);
  } else {
#pragma unroll 1
    for (int c0 = 0; c0 < D; c0 += 32 * kMFK) {
      mf_load4(arow + c0 + 4 * q, D - c0 - 4 * q, ar);
      mf_load4(brow + c0 + 4 * q, D - c0 - 4 * q, bv);
      mf_acc4(ar, bv, p);
    }
  }
  float s = __fadd_rn(__fadd_rn(p[0], p[1]), __fadd_rn(p[2], p[3]));  // xor 1, 2
#pragma unroll
  for (int o = 1; o < 8; o <<= 1) s = __fadd_rn(s, __shfl_xor_sync(kFullMask, s, o));
  return s;
}

// Scalar (any D, any alignment): warp_d2's own layout, lane l loads b[l + 32 j] (128 B per warp
// load), 4 edges per step, the xor tree on each of them.

// v[j] = row[32 j] where 32 j < rem, else 0 (row = B or A row + c0 + lane, rem = D - c0 - lane).
__device__ __forceinline__ void mf_load1(const float* __restrict__ row, int rem,
                                         float (&v)[kMFK]) {
#pragma unroll
  for (int j = 0; j < kMFK; ++j) v[j] = ldg_or0(row + 32 * j, 32 * j < rem);
}

// w[u] = warp_d2 of edge u (B row brow[u]), in all lanes; ar as in mf_d2_vec4 (the B loads
// zero-fill: 32 registers kept across the row loop would spill here).
__device__ __forceinline__ void mf_d2_scalar(const float* __restrict__ arow,
                                             const float* const (&brow)[4], int D, int lane,
                                             bool resident, float (&ar)[kMFK], float (&w)[4]) {
  float p[4] = {0.f, 0.f, 0.f, 0.f};
  auto chunk = [&](int c0) {
    float bv[4][kMFK];
#pragma unroll
    for (int u = 0; u < 4; ++u) mf_load1(brow[u] + c0 + lane, D - c0 - lane, bv[u]);
#pragma unroll
    for (int u = 0; u < 4; ++u)
#pragma unroll
      for (int j = 0; j < kMFK; ++j) {
        const float t = __fsub_rn(ar[j], bv[u][j]);
        p[u] = __fmaf_rn(t, t, p[u]);
      }
  };
  if (resident) {
    chunk(0);
  } else {
#pragma unroll 1
    for (int c0 = 0; c0 < D; c0 += 32 * kMFK) {
      mf_load1(arow + c0 + lane, D - c0 - lane, ar);
      chunk(c0);
    }
  }
#pragma unroll
  for (int o = 1; o < 32; o <<= 1)
#pragma unroll
    for (int u = 0; u < 4; ++u) p[u] = __fadd_rn(p[u], __shfl_xor_sync(kFullMask, p[u], o));
#pragma unroll
  for (int u = 0; u < 4; ++u) w[u] = p[u];
}

// Inclusive prefix sum of v over the warp's lanes (shfl_up tree; warp-uniform call).
__device__ __forceinline__ int warp_inclusive_sum(int v, int lane) {
#pragma unroll
  for (int o = 1; o < 32; o <<= 1) {
    const int t = __shfl_up_sync(kFullMask, v, o);
    if (lane >= o) v += t;
  }
  return v;
}

// out[inc - cnt ..] = the column offsets (32 * lane + bit) of the set bits of each lane's word,
// ascending over the warp (cnt = popc(word), inc = its inclusive prefix sum over the lanes; warp-
// uniform call). Bits crowded into few words (the benchmark's ~32 hits of a row sit in 1-2 words)
// go word by word, a lane per bit, rather than up to 32 iterations of the lane holding them;
// scattered bits go lane by lane.
__device__ __forceinline__ void mf_list_bits(uint32_t word, int cnt, int inc, int lane,
                                             uint16_t* out) {
  uint32_t nz = __ballot_sync(kFullMask, word != 0u);
  const int most = static_cast<int>(__reduce_max_sync(kFullMask, static_cast<unsigned>(cnt)));
  if (__popc(nz) < most) {
    while (nz) {  // uniform
      const int wl = __ffs(nz) - 1;
      nz &= nz - 1;
      const uint32_t wv = __shfl_sync(kFullMask, word, wl);
      const int at = __shfl_sync(kFullMask, inc - cnt, wl);
      if ((wv >> lane) & 1u)
        out[at + __popc(wv & ((1u << lane) - 1u))] = static_cast<uint16_t>(wl * 32 + lane);
    }
  } else {
    int p = inc - cnt;
    uint32_t x = word;
    while (x) {
      const int bit = __ffs(x) - 1;
      x &= x - 1;
      out[p++] = static_cast<uint16_t>(lane * 32 + bit);
    }
  }
}

// One row n < n_cov of the warp kernel below (also the block kernel's path for a group of rows
// that straddles two pairs): the warp's list `my`, A / B registers as described there.
template <bool VEC4>
__device__ __forceinline__ void mf_fill_row(const float* __restrict__ xa,
                                            const float* __restrict__ xb, const RadiusMeta& meta,
                                            int64_t D, const uint32_t* __restrict__ mask,
                                            const int64_t* __restrict__ hits,
                                            const int64_t* __restrict__ incl, int64_t k,
                                            int64_t* __restrict__ src, int64_t* __restrict__ dst,
                                            float* __restrict__ dist, int64_t n, uint16_t* my,
                                            float4 (&a4)[kMFK], float4 (&b4)[kMFK],
                                            float (&a1)[kMFK]) {
  const int lane = threadIdx.x & 31;
  const int Di = static_cast<int>(D);
  const bool resident = Di <= 32 * kMFK;
  const int q = lane & 7;   // VEC4: lane within its group
  const int g = lane >> 3;  // VEC4: the group: edge i + g of step i
  const int64_t h = hits[n];
  if (h == 0 || (k >= 0 && h > k)) return;  // uniform
  const int64_t b = find_bucket(meta.pa, meta.B, n);
  const int64_t nl = n - meta.pa[b];
  const int64_t b0 = meta.pb[b];
  const int64_t tcn = meta.tc[b];
  const int W = static_cast<int>(kSWords * tcn);  // M_pair < 2^31: W < 2^26
  const uint32_t* rowm = mask + kSWords * (meta.slot[b] + nl * tcn);
  const float* arow = xa + n * D;
  const int64_t pos0 = incl[n] - h;
  if (resident) {
    if constexpr (VEC4)
      mf_load4(arow + 4 * q, Di - 4 * q, a4);
    else
      mf_load1(arow + lane, Di - lane, a1);
  }
  int64_t run = 0;
  for (int c0 = 0; c0 < W && run < h; c0 += 32) {
    const uint32_t word = c0 + lane < W ? rowm[c0 + lane] : 0u;
    const int cnt = __popc(word);
    const int inc = warp_inclusive_sum(cnt, lane);
    const int T = __shfl_sync(kFullMask, inc, 31);
    if (T == 0) continue;  // uniform
    mf_list_bits(word, cnt, inc, lane, my);  // my[0 .. T), ascending
    __syncwarp();
    const int64_t col0 = b0 + static_cast<int64_t>(c0) * 32;
    for (int e0 = 0; e0 < T; e0 += 32) {
      const int ne = min(T - e0, 32);
      // lanes past ne repeat the last edge: computed in the last step, never written
      const int col = my[e0 + min(lane, ne - 1)];
      float mine = 0.f;
      for (int i = 0; i < ne; i += 4) {  // edges i .. i+3 (uniform)
        if constexpr (VEC4) {
          const int64_t m = col0 + __shfl_sync(kFullMask, col, i + g);
          const float w = mf_d2_vec4(arow, xb + m * D, Di, q, resident, a4, b4);
          const float v = __shfl_sync(kFullMask, w, (lane & 3) * 8);  // edge i + lane % 4
          if ((lane >> 2) == (i >> 2)) mine = v;
        } else {
          const float* br[4];
#pragma unroll
          for (int u = 0; u < 4; ++u)
            br[u] = xb + (col0 + __shfl_sync(kFullMask, col, i + u)) * D;
          float w[4];
          mf_d2_scalar(arow, br, Di, lane, resident, a1, w);
#pragma unroll
          for (int u = 0; u < 4; ++u)
            if (lane == i + u) mine = w[u];
        }
      }
      if (lane < ne) {
        const int64_t pos = pos0 + run + e0 + lane;
        src[pos] = n;
        dst[pos] = col0 + col;
        dist[pos] = __fsqrt_rn(mine);
      }
    }
    __syncwarp();  // the list is rewritten for the next words
    run += T;
  }
}

// Rows n < n_cov, one warp per row: the row's words (4 per column tile, ascending columns) are
// read 32 at a time; a warp prefix sum of their popcounts gives every set bit its rank, the
// bits' column offsets go to a per-warp list, and the warp takes the list 32 edges at a time,
// 4 per step; lane e keeps edge e's distance (sqrt(warp_d2), the canonical distance) and writes
// the edge. Positions incl[n] - hits[n] + rank: the edges of a row come out in ascending dst,
// exactly hits[n] of them. D < 2^24 on this path (radius_edges_cuda): int offsets in a row.
// Min 2 blocks per SM (<= 128 registers): without it ptxas stayed near 80 registers and issued
// a step's 8 B loads 1-4 at a time, each round trip exposed.
template <bool VEC4>
__global__ void __launch_bounds__(kMFWarps * 32, 2)
    radius_mask_fill_kernel(const float* __restrict__ xa, const float* __restrict__ xb,
                            RadiusMeta meta, int64_t n_cov, int64_t D,
                            const uint32_t* __restrict__ mask, const int64_t* __restrict__ hits,
                            const int64_t* __restrict__ incl, int64_t k,
                            int64_t* __restrict__ src, int64_t* __restrict__ dst,
                            float* __restrict__ dist) {
  __shared__ uint16_t list[kMFWarps][32 * 32];
  const int warp = threadIdx.x >> 5;
  uint16_t* my = list[warp];
  float4 a4[kMFK];  // VEC4: the lane's A values (resident) or scratch
  float4 b4[kMFK];  // VEC4: the B loads; zeros where the resident path never loads
  float a1[kMFK];   // scalar: the lane's A values (resident) or scratch
#pragma unroll
  for (int j = 0; j < kMFK; ++j) b4[j] = make_float4(0.f, 0.f, 0.f, 0.f);
  for (int64_t n = static_cast<int64_t>(blockIdx.x) * kMFWarps + warp; n < n_cov;
       n += static_cast<int64_t>(gridDim.x) * kMFWarps) {
    mf_fill_row<VEC4>(xa, xb, meta, D, mask, hits, incl, k, src, dst, dist, n, my, a4, b4, a1);
  }
}

// ---- bitmask fill, block variant (VEC4, D <= 32 kMFK; ESWN_RADIUS_FILL=block) ---------------
//
// Why: radius_mask_fill_kernel's warps each read their own hits' B rows from L2. On the
// benchmark's clustered data the 8 rows of a block hit nearly the same ~32 B rows, but the 8
// warps miss in L1 at the same moment, so L2 served ~1 GB of B rows (148.6 us on the H100, the
// L2 rate). Here the block stages, per 1024-column word group of its rows, the union of its rows'
// hit columns in shared memory (kMBRows B rows at a time, each read from L2 once), and every
// warp computes its own row's distances from there with mf_acc4: the same arithmetic on the same
// values as the warp kernel, so the same bits (tests/cuda_radius_fill_check.py).
// A group of 8 rows that straddles two pairs, or runs past n_cov, takes the warp kernel's code
// (mf_fill_row) for each of its rows. Rows with no edge or with hits > k write nothing here (k:
// radius_select_kernel), as in the warp kernel, but still take part in the block's barriers.
constexpr int kMBRows = 32;  // B rows staged per step: 32 x 1 KB (D <= 256)
constexpr size_t kMBSmem = static_cast<size_t>(kMBRows) * 32 * kMFK * sizeof(float) +
                           kMFWarps * 32 * 32 * sizeof(uint16_t) +  // per-warp edge lists
                           32 * 32 * sizeof(uint16_t) +             // the union's columns
                           kMFWarps * 32 * sizeof(uint32_t);        // the rows' words

// B row of smem slot s, lane q's float4s at 32 j + 4 q (j < kMFK, 32 j + 4 q < D), else kept
// (the resident path's zeros): mf_load4<true>'s values, from shared memory.
__device__ __forceinline__ void mb_load4(const float4* __restrict__ row4, int rem,
                                         float4 (&v)[kMFK]) {
#pragma unroll
  for (int j = 0; j < kMFK; ++j)
    if (32 * j < rem) v[j] = row4[8 * j];
}

__global__ void __launch_bounds__(kMFWarps * 32, 2)
    radius_mask_fill_block_kernel(const float* __restrict__ xa, const float* __restrict__ xb,
                                  RadiusMeta meta, int64_t n_cov, int64_t D,
                                  const uint32_t* __restrict__ mask,
                                  const int64_t* __restrict__ hits,
                                  const int64_t* __restrict__ incl, int64_t k,
                                  int64_t* __restrict__ src, int64_t* __restrict__ dst,
                                  float* __restrict__ dist) {
  extern __shared__ __align__(16) unsigned char mb_smem[];
  float4* bsh = reinterpret_cast<float4*>(mb_smem);  // [kMBRows][8 kMFK] float4
  uint16_t* lists = reinterpret_cast<uint16_t*>(bsh + kMBRows * 8 * kMFK);  // [warps][1024]
  uint16_t* ulist = lists + kMFWarps * 1024;                                 // [1024]
  uint32_t* wsh = reinterpret_cast<uint32_t*>(ulist + 1024);                 // [warps][32]
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  uint16_t* my = lists + warp * 1024;
  const int Di = static_cast<int>(D);
  const int D4 = Di / 4;
  const int q = lane & 7;
  const int g = lane >> 3;
  float4 a4[kMFK];
  float4 b4[kMFK];
  float a1[kMFK];  // unused (the scalar path's registers in mf_fill_row's signature)
#pragma unroll
  for (int j = 0; j < kMFK; ++j) a4[j] = b4[j] = make_float4(0.f, 0.f, 0.f, 0.f);
  for (int64_t grp = blockIdx.x; grp * kMFWarps < n_cov; grp += gridDim.x) {
    const int64_t n0 = grp * kMFWarps;
    const int64_t n = n0 + warp;
    // uniform over the block: every warp evaluates the same loads
    const int64_t nl_last = n0 + kMFWarps - 1;
    const int64_t b = nl_last < n_cov ? find_bucket(meta.pa, meta.B, n0) : int64_t{-1};
    const bool same = b >= 0 && meta.pa[b + 1] > nl_last;
    if (!same) {
      if (n < n_cov) mf_fill_row<true>(xa, xb, meta, D, mask, hits, incl, k, src, dst, dist, n,
                                       my, a4, b4, a1);
      __syncthreads();  // the lists are reused by the next group
      continue;
    }
    const int64_t h = hits[n];
    const bool active = h > 0 && !(k >= 0 && h > k);
    const int64_t nl = n - meta.pa[b];
    const int64_t b0 = meta.pb[b];
    const int64_t tcn = meta.tc[b];
    const int W = static_cast<int>(kSWords * tcn);
    const uint32_t* rowm = mask + kSWords * (meta.slot[b] + nl * tcn);
    const int64_t pos0 = active ? incl[n] - h : 0;
    if (active) mf_load4<true>(xa + n * D + 4 * q, Di - 4 * q, a4);
    int64_t run = 0;
    int c0 = 0;
    // every warp of the block takes the same word groups, while some row still has edges left
    while (__syncthreads_or(c0 < W && active && run < h)) {
      const uint32_t word = (active && c0 + lane < W) ? rowm[c0 + lane] : 0u;
      wsh[warp * 32 + lane] = word;
      // the row's own list: my[0 .. T), its bits' column offsets in the group, ascending
      const int cnt = __popc(word);
      const int inc = warp_inclusive_sum(cnt, lane);
      const int T = __shfl_sync(kFullMask, inc, 31);
      mf_list_bits(word, cnt, inc, lane, my);
      __syncthreads();  // wsh complete
      uint32_t uw = 0;
#pragma unroll
      for (int w = 0; w < kMFWarps; ++w) uw |= wsh[w * 32 + lane];
      const int ucnt = __popc(uw);
      const int uinc = warp_inclusive_sum(ucnt, lane);
      const int U = __shfl_sync(kFullMask, uinc, 31);
      const int upre = uinc - ucnt;  // union bits in the words before this lane's
      if (warp == 0) mf_list_bits(uw, ucnt, uinc, lane, ulist);
      const int64_t col0 = b0 + static_cast<int64_t>(c0) * 32;
      int ea = 0;  // the row's next edge (its list is ascending, so are its union ranks)
      for (int u0 = 0; u0 < U; u0 += kMBRows) {  // uniform
        const int nu = min(U - u0, kMBRows);
        __syncthreads();  // ulist written; the previous step's bsh readers are done
        for (int i = threadIdx.x; i < nu * D4; i += kMFWarps * 32) {
          const int s = i / D4;
          const int e = i - s * D4;
          bsh[s * 8 * kMFK + e] =
              __ldg(reinterpret_cast<const float4*>(xb + (col0 + ulist[u0 + s]) * D) + e);
        }
        __syncthreads();
        // the row's edges whose union rank lies in [u0, u0 + nu): my[ea .. eb)
        int eb = ea;
        while (true) {  // uniform in the warp
          const int idx = eb + lane;
          const int col = idx < T ? my[idx] : 0;
          const int wl = col >> 5;
          const uint32_t wv = __shfl_sync(kFullMask, uw, wl);
          const int ur = __shfl_sync(kFullMask, upre, wl) + __popc(wv & ((1u << (col & 31)) - 1u));
          const bool in = idx < T && ur < u0 + nu;
          const uint32_t bal = __ballot_sync(kFullMask, in);
          eb += __popc(bal);
          if (bal != kFullMask) break;
        }
        for (int e0 = ea; e0 < eb; e0 += 32) {
          const int ne = min(eb - e0, 32);
          const int col = my[e0 + min(lane, ne - 1)];
          // the edge's slot in bsh: its union rank - u0
          const int wl = col >> 5;
          const uint32_t wv = __shfl_sync(kFullMask, uw, wl);
          const int slot = __shfl_sync(kFullMask, upre, wl) +
                           __popc(wv & ((1u << (col & 31)) - 1u)) - u0;
          float mine = 0.f;
          for (int i = 0; i < ne; i += 4) {  // edges i .. i+3 (uniform)
            const int sl = __shfl_sync(kFullMask, slot, i + g);
            mb_load4(bsh + sl * 8 * kMFK + q, Di - 4 * q, b4);
            float pp[4] = {0.f, 0.f, 0.f, 0.f};
            mf_acc4(a4, b4, pp);
            float w = __fadd_rn(__fadd_rn(pp[0], pp[1]), __fadd_rn(pp[2], pp[3]));
#pragma unroll
            for (int o = 1; o < 8; o <<= 1) w = __fadd_rn(w, __shfl_xor_sync(kFullMask, w, o));
            const float v = __shfl_sync(kFullMask, w, (lane & 3) * 8);  // edge i + lane % 4
            if ((lane >> 2) == (i >> 2)) mine = v;
          }
          if (lane < ne) {
            const int64_t pos = pos0 + run + e0 + lane;
            src[pos] = n;
            dst[pos] = col0 + col;
            dist[pos] = __fsqrt_rn(mine);
          }
        }
        ea = eb;
      }
      __syncthreads();  // lists, ulist and wsh are rewritten for the next word group
      run += T;
      c0 += 32;
    }
  }
}

}  // namespace cuda
}  // namespace eswn_ops
