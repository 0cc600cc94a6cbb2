// CPU kernels of radius_edges and radius_edges_backward (semantics: docs/kernel_contract.md).
//
// Forward design
// --------------
// * The A-nodes of every pair are cut into chunks of R rows (16 <= R <= 256, never spanning two
//   pairs; R shrinks so that every thread gets several chunks). Threads take chunks from a
//   shared counter (dynamic load balancing); a chunk's result depends only on the chunk, so the
//   output is identical for any thread count and schedule.
// * A chunk walks its pair's B points in tiles of `tile` points (D * tile <= 8192 values). Each
//   tile is transposed once into a thread-local (D, tile) buffer and reused by every row of the
//   chunk: four A rows at a time, the squared distances to all points of the tile are
//   accumulated by direct differences (fp32 for fp32/fp16/bf16, fp64 for fp64) in registers,
//   the point loop innermost (vectorised; on x86-64 with GCC the micro-kernel is compiled for
//   AVX-512, AVX2+FMA and the baseline ISA and picked at run time), and compared with r*r
//   into 16-bit hit masks.
// * Set mask bits become hits (row-in-chunk, dst, squared distance) appended to a thread-local
//   list, copied to an exact-size per-chunk list when the chunk ends: one distance pass does the
//   count and the fill, nothing is recomputed. With max_neighbors = k each row keeps a bounded
//   max-heap of its k best (distance, dst) candidates, re-sorted by dst when the chunk ends.
// * A shared atomic edge count lets max_edges stop the storing early: once the count exceeds
//   max_edges every chunk only counts (popcounts), so the error (with the exact count) is raised
//   before src/dst/dist are allocated and without holding much more than max_edges hits.
// * Prefix sum over the per-row counts gives the CSR offsets; a parallel fill writes src, dst,
//   dist in canonical (src, dst) order (within a row, hits arrive in increasing dst) and frees
//   each chunk's list as it goes.
//
// Peak extra memory (beyond inputs and outputs): sizeof(Hit) * E (12 bytes per edge for fp32,
// 16 for fp64) + 8 * (NA + 1) bytes of row offsets + per thread: the (D, tile) tile, a (4, tile)
// distance block and masks (< 48 KiB), the current chunk's hit list (<= 2x its hits) and, with
// max_neighbors = k, R * min(k, M_b) heap entries. Never an N x M buffer. Non-contiguous inputs
// are copied (contiguous()); fp16/bf16 inputs are converted to fp32 copies (O(input)).
// Measured (B=8, N=M=1024, D=16, E=261k): 7.5 MiB peak RSS growth including the 5 MiB of
// outputs, vs 49 MiB for torch.cdist + (<= r) + nonzero.
//
// Backward: grad_xa is a CSR reduction over src (src sorted: ranges from counts; if a caller
// passes an unsorted src, a stable counting sort is used instead, same result order: ascending
// e); grad_xb groups edges by dst with a stable counting sort (O(E + NB) extra), so every
// reduction runs in ascending e. Parallel over nodes, no atomics, deterministic.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/util/Exception.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <tuple>
#include <vector>

#include "cpu/x86_dispatch.h"
#include "eswn_ops/checks.h"

namespace eswn_ops {
namespace cpu {
namespace {

constexpr int64_t kMaxChunkRows = 256;  // A rows per chunk: 16..256, see chunk_rows()
constexpr int kRowBlock = 4;        // A rows per distance micro-kernel call
constexpr int64_t kMBlock = 16;     // points per register block; tiles are padded to this
constexpr int64_t kTileElems = 8192;  // D * tile (32 KiB in fp32)

// ---------------------------------------------------------------------------------------------
// Distance micro-kernel: out[i * ldo + m] = sum_d (a_i[d] - tileT[d * ldt + m])^2 for i < 4,
// m < tpad (a multiple of kMBlock), and mask[i * ldm + m / kMBlock] bit (m % kMBlock) set where
// out <= r2. Accumulators of a 16-point block live in registers across the whole d loop.
template <typename T>
#if defined(__GNUC__)
__attribute__((always_inline))
#endif
inline void sqdist4_impl(const T* __restrict a0, const T* __restrict a1, const T* __restrict a2,
                         const T* __restrict a3, const T* __restrict tileT, int64_t D,
                         int64_t ldt, int64_t tpad, T r2, T* __restrict out, int64_t ldo,
                         uint16_t* __restrict mask, int64_t ldm) {
  for (int64_t m0 = 0; m0 < tpad; m0 += kMBlock) {
    T s0[kMBlock], s1[kMBlock], s2[kMBlock], s3[kMBlock];
    for (int j = 0; j < kMBlock; ++j) {
      s0[j] = T(0);
      s1[j] = T(0);
      s2[j] = T(0);
      s3[j] = T(0);
    }
    for (int64_t d = 0; d < D; ++d) {
      const T* __restrict c = tileT + d * ldt + m0;
      const T v0 = a0[d], v1 = a1[d], v2 = a2[d], v3 = a3[d];
      for (int j = 0; j < kMBlock; ++j) {
        const T cj = c[j];
        const T e0 = v0 - cj, e1 = v1 - cj, e2 = v2 - cj, e3 = v3 - cj;
        s0[j] += e0 * e0;
        s1[j] += e1 * e1;
        s2[j] += e2 * e2;
        s3[j] += e3 * e3;
      }
    }
    uint32_t k0 = 0, k1 = 0, k2 = 0, k3 = 0;  // bit j: point m0 + j is within r
    for (int j = 0; j < kMBlock; ++j) {
      out[m0 + j] = s0[j];
      out[ldo + m0 + j] = s1[j];
      out[2 * ldo + m0 + j] = s2[j];
      out[3 * ldo + m0 + j] = s3[j];
      k0 |= static_cast<uint32_t>(s0[j] <= r2) << j;
      k1 |= static_cast<uint32_t>(s1[j] <= r2) << j;
      k2 |= static_cast<uint32_t>(s2[j] <= r2) << j;
      k3 |= static_cast<uint32_t>(s3[j] <= r2) << j;
    }
    const int64_t blk = m0 / kMBlock;
    mask[blk] = static_cast<uint16_t>(k0);
    mask[ldm + blk] = static_cast<uint16_t>(k1);
    mask[2 * ldm + blk] = static_cast<uint16_t>(k2);
    mask[3 * ldm + blk] = static_cast<uint16_t>(k3);
  }
}

template <typename T>
using Sqdist4Fn = void (*)(const T*, const T*, const T*, const T*, const T*, int64_t, int64_t,
                           int64_t, T, T*, int64_t, uint16_t*, int64_t);

#define ESWN_SQDIST4_ARGS                                                                    \
  const T *a0, const T *a1, const T *a2, const T *a3, const T *tileT, int64_t D, int64_t ldt, \
      int64_t tpad, T r2, T *out, int64_t ldo, uint16_t *mask, int64_t ldm
#define ESWN_SQDIST4_CALL \
  sqdist4_impl<T>(a0, a1, a2, a3, tileT, D, ldt, tpad, r2, out, ldo, mask, ldm)

template <typename T>
void sqdist4_default(ESWN_SQDIST4_ARGS) {
  ESWN_SQDIST4_CALL;
}

#ifdef ESWN_X86_SIMD
template <typename T>
__attribute__((target("avx2,fma"))) void sqdist4_avx2(ESWN_SQDIST4_ARGS) {
  ESWN_SQDIST4_CALL;
}
template <typename T>
__attribute__((target("avx512f,avx512vl,avx2,fma,prefer-vector-width=512"))) void sqdist4_avx512(
    ESWN_SQDIST4_ARGS) {
  ESWN_SQDIST4_CALL;
}
#endif

template <typename T>
Sqdist4Fn<T> pick_sqdist4() {
#ifdef ESWN_X86_SIMD
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl")) {
    return &sqdist4_avx512<T>;
  }
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
    return &sqdist4_avx2<T>;
  }
#endif
  return &sqdist4_default<T>;
}

template <typename T>
Sqdist4Fn<T> sqdist4_fn() {
  static const Sqdist4Fn<T> fn = pick_sqdist4<T>();
  return fn;
}

// ---------------------------------------------------------------------------------------------
// Checks

std::vector<int64_t> read_ptr(const at::Tensor& ptr, const char* name, int64_t rows) {
  const at::Tensor p = ptr.to(at::kLong).contiguous();
  const int64_t n = p.numel();
  const int64_t* v = p.data_ptr<int64_t>();
  std::vector<int64_t> out(v, v + n);
  TORCH_CHECK_VALUE(n >= 1, name, " must have at least one entry (B+1 offsets)");
  TORCH_CHECK_VALUE(out[0] == 0, name, "[0] must be 0, got ", out[0]);
  for (int64_t i = 1; i < n; ++i) {
    TORCH_CHECK_VALUE(out[i] >= out[i - 1], name, " must be monotone (non-decreasing), but ",
                      name, "[", i, "] = ", out[i], " < ", name, "[", i - 1, "] = ", out[i - 1]);
  }
  TORCH_CHECK_VALUE(out[n - 1] == rows, name, "[-1] must equal the number of rows (", rows,
                    "), got ", out[n - 1]);
  return out;
}

template <typename T>
void check_finite(const at::Tensor& x, const char* name) {
  const T* p = x.data_ptr<T>();
  const int64_t n = x.numel();
  std::atomic<bool> bad{false};
  at::parallel_for(0, n, 1 << 16, [&](int64_t b, int64_t e) {
    // x * 0 is 0 for finite x and NaN for +-inf / NaN; per-lane partial sums vectorise.
    constexpr int L = 16;
    T acc[L] = {};
    int64_t i = b;
    for (; i + L <= e; i += L) {
      for (int j = 0; j < L; ++j) acc[j] += p[i + j] * T(0);
    }
    T s = T(0);
    for (; i < e; ++i) s += p[i] * T(0);
    for (int j = 0; j < L; ++j) s += acc[j];
    if (s != T(0)) bad.store(true, std::memory_order_relaxed);
  });
  TORCH_CHECK_VALUE(!bad.load(), name, " contains non-finite values (inf or NaN)");
}

at::ScalarType compute_type(at::ScalarType t) {
  return t == at::kDouble ? at::kDouble : at::kFloat;
}

// ---------------------------------------------------------------------------------------------
// Forward

template <typename T>
struct Hit {
  int32_t row;  // row within the chunk
  int32_t m;    // B point within the pair
  T d2;         // squared distance
};

template <typename T>
struct HitLess {  // (distance, dst) lexicographic: the "nearer" candidate is smaller
  bool operator()(const Hit<T>& x, const Hit<T>& y) const {
    return x.d2 < y.d2 || (x.d2 == y.d2 && x.m < y.m);
  }
};

struct Chunk {
  int64_t row0;  // first A row
  int64_t nrows;
  int64_t b0;  // first B row of the pair
  int64_t mb;  // points of the pair's B side
};

template <typename T>
std::tuple<at::Tensor, at::Tensor, at::Tensor> radius_forward(
    const at::Tensor& xa, const at::Tensor& xb, const std::vector<int64_t>& pa,
    const std::vector<int64_t>& pb, double r, int64_t max_neighbors, int64_t max_edges,
    at::ScalarType out_dtype) {
  const int64_t NA = xa.size(0);
  const int64_t D = xa.size(1);
  const int64_t B = static_cast<int64_t>(pa.size()) - 1;
  const T* xa_p = xa.data_ptr<T>();
  const T* xb_p = xb.data_ptr<T>();
  const T r2 = static_cast<T>(r * r);  // +inf for r = inf (or when r*r overflows T)
  const bool limited = max_edges >= 0;
  const int64_t k = max_neighbors;

  // rows per chunk: large enough to amortise the tile transposition, small enough to give
  // every thread several chunks
  const int64_t nthreads_max = std::max<int64_t>(1, at::get_num_threads());
  const int64_t R = std::min<int64_t>(
      kMaxChunkRows,
      std::max<int64_t>(16, (NA / (8 * nthreads_max) + kRowBlock - 1) / kRowBlock * kRowBlock));
  std::vector<Chunk> chunks;
  for (int64_t b = 0; b < B; ++b) {
    const int64_t mb = pb[b + 1] - pb[b];
    if (mb == 0) continue;
    TORCH_CHECK_VALUE(mb <= std::numeric_limits<int32_t>::max(),
                      "radius_edges supports at most 2^31-1 B points per pair, pair ", b,
                      " has ", mb);
    for (int64_t row0 = pa[b]; row0 < pa[b + 1]; row0 += R) {
      chunks.push_back({row0, std::min(R, pa[b + 1] - row0), pb[b], mb});
    }
  }
  const int64_t nchunks = static_cast<int64_t>(chunks.size());
  std::vector<std::vector<Hit<T>>> hits(nchunks);
  std::vector<int64_t> row_ptr(NA + 1, 0);  // counts at [row + 1], then prefix sums
  std::atomic<int64_t> total{0};
  std::atomic<bool> overflow{false};
  std::atomic<int64_t> next{0};

  const int64_t tile_cap =
      std::max<int64_t>(kMBlock, (kTileElems / std::max<int64_t>(D, 1)) / kMBlock * kMBlock);
  const Sqdist4Fn<T> sqdist4 = sqdist4_fn<T>();

  auto worker = [&]() {
    const int64_t nblk_cap = tile_cap / kMBlock + 4;  // + padding for 64-bit mask reads
    std::vector<T> tileT(static_cast<size_t>(std::max<int64_t>(D, 1) * tile_cap));
    std::vector<T> dist(static_cast<size_t>(kRowBlock * tile_cap));
    std::vector<uint16_t> mask(static_cast<size_t>(kRowBlock * nblk_cap), 0);
    std::vector<std::vector<Hit<T>>> heaps(k > 0 ? R : 0);
    std::vector<Hit<T>> local;  // the current chunk's hits (thread-local: no false sharing)
    int64_t raw[kMaxChunkRows];
    const HitLess<T> less;
    for (;;) {
      const int64_t c = next.fetch_add(1, std::memory_order_relaxed);
      if (c >= nchunks) break;
      const Chunk ch = chunks[c];
      bool store = !overflow.load(std::memory_order_relaxed);
      local.clear();
      for (int64_t i = 0; i < ch.nrows; ++i) raw[i] = 0;
      if (k > 0) {
        for (int64_t i = 0; i < ch.nrows; ++i) heaps[i].clear();
      }
      const T* xbp = xb_p + ch.b0 * D;
      int64_t reported = 0;  // edges of this chunk already added to `total`
      for (int64_t m0 = 0; m0 < ch.mb; m0 += tile_cap) {
        const int64_t t = std::min(tile_cap, ch.mb - m0);
        const int64_t tpad = (t + kMBlock - 1) / kMBlock * kMBlock;
        const int64_t nblk = tpad / kMBlock;
        const int64_t ldm = (nblk + 3) / 4 * 4;  // mask row stride: whole 64-bit words
        // bits of the last block that are real points (not padding)
        const uint16_t last_valid = static_cast<uint16_t>(
            (t % kMBlock == 0) ? 0xffffu : ((1u << static_cast<uint32_t>(t % kMBlock)) - 1u));
        // transpose the tile: tileT[d, j] = xb[b0 + m0 + j, d]; zero padding
        for (int64_t j = 0; j < t; ++j) {
          const T* src = xbp + (m0 + j) * D;
          for (int64_t d = 0; d < D; ++d) tileT[d * tpad + j] = src[d];
        }
        for (int64_t d = 0; d < D; ++d) {
          for (int64_t j = t; j < tpad; ++j) tileT[d * tpad + j] = T(0);
        }
        for (int64_t i0 = 0; i0 < ch.nrows; i0 += kRowBlock) {
          const int64_t nr = std::min<int64_t>(kRowBlock, ch.nrows - i0);
          const T* ap[kRowBlock];
          for (int q = 0; q < kRowBlock; ++q) {
            ap[q] = xa_p + (ch.row0 + i0 + std::min<int64_t>(q, nr - 1)) * D;
          }
          sqdist4(ap[0], ap[1], ap[2], ap[3], tileT.data(), D, tpad, tpad, r2, dist.data(), tpad,
                  mask.data(), ldm);
          for (int64_t q = 0; q < nr; ++q) {
            const int64_t i = i0 + q;
            const T* dq = dist.data() + q * tpad;
            uint16_t* mq = mask.data() + q * ldm;
            mq[nblk - 1] &= last_valid;
            for (int64_t blk = nblk; blk < ldm; ++blk) mq[blk] = 0;
            int64_t cnt = 0;
            for (int64_t w = 0; w < ldm; w += 4) {  // 64 points per word
              uint64_t bits;
              std::memcpy(&bits, mq + w, sizeof(bits));
              if (bits == 0) continue;
              if (!store || k == 0) {
                cnt += __builtin_popcountll(bits);
                continue;
              }
              do {
                const int64_t j = w * kMBlock + __builtin_ctzll(bits);
                bits &= bits - 1;
                ++cnt;
                const Hit<T> h{static_cast<int32_t>(i), static_cast<int32_t>(m0 + j), dq[j]};
                if (k < 0) {
                  local.push_back(h);
                } else {
                  std::vector<Hit<T>>& hp = heaps[i];
                  if (static_cast<int64_t>(hp.size()) < k) {
                    hp.push_back(h);
                    std::push_heap(hp.begin(), hp.end(), less);
                  } else if (less(h, hp.front())) {
                    std::pop_heap(hp.begin(), hp.end(), less);
                    hp.back() = h;
                    std::push_heap(hp.begin(), hp.end(), less);
                  }
                }
              } while (bits != 0);
            }
            raw[i] += cnt;
          }
        }
        // report this chunk's (kept) edge count so far; stop storing once max_edges is exceeded
        int64_t kept = 0;
        for (int64_t i = 0; i < ch.nrows; ++i) kept += (k < 0) ? raw[i] : std::min(k, raw[i]);
        const int64_t now = total.fetch_add(kept - reported, std::memory_order_relaxed) +
                            (kept - reported);
        reported = kept;
        if (limited && now > max_edges) overflow.store(true, std::memory_order_relaxed);
        if (store && overflow.load(std::memory_order_relaxed)) {
          store = false;
          std::vector<Hit<T>>().swap(local);
          for (auto& hp : heaps) std::vector<Hit<T>>().swap(hp);
        }
      }
      for (int64_t i = 0; i < ch.nrows; ++i) {
        row_ptr[ch.row0 + i + 1] = (k < 0) ? raw[i] : std::min(k, raw[i]);
      }
      if (store && k > 0) {
        // kept candidates, row by row, each row sorted by dst
        for (int64_t i = 0; i < ch.nrows; ++i) {
          std::vector<Hit<T>>& hp = heaps[i];
          std::sort(hp.begin(), hp.end(),
                    [](const Hit<T>& x, const Hit<T>& y) { return x.m < y.m; });
          local.insert(local.end(), hp.begin(), hp.end());
        }
      }
      if (store && !local.empty()) hits[c].assign(local.begin(), local.end());  // exact size
    }
  };
  if (nchunks > 0) {
    const int64_t nthreads = std::min<int64_t>(at::get_num_threads(), nchunks);
    at::parallel_for(0, nthreads, 1, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) worker();
    });
  }

  const int64_t E = total.load();
  if (limited) {
    TORCH_CHECK_VALUE(E <= max_edges, "radius_edges would select ", E,
                      " edges, more than max_edges=", max_edges);
  }
  for (int64_t n = 0; n < NA; ++n) row_ptr[n + 1] += row_ptr[n];
  TORCH_INTERNAL_ASSERT(row_ptr[NA] == E, "radius_edges: edge count mismatch");

  const auto lopt = xa.options().dtype(at::kLong);
  at::Tensor src = at::empty({E}, lopt);
  at::Tensor dst = at::empty({E}, lopt);
  at::Tensor dist = at::empty({E}, xa.options());  // compute dtype T
  int64_t* src_p = src.data_ptr<int64_t>();
  int64_t* dst_p = dst.data_ptr<int64_t>();
  T* dist_p = dist.data_ptr<T>();
  at::parallel_for(0, nchunks, 1, [&](int64_t c0, int64_t c1) {
    int64_t cursor[kMaxChunkRows];
    for (int64_t c = c0; c < c1; ++c) {
      const Chunk& ch = chunks[c];
      for (int64_t i = 0; i < ch.nrows; ++i) cursor[i] = row_ptr[ch.row0 + i];
      for (const Hit<T>& h : hits[c]) {
        const int64_t p = cursor[h.row]++;
        src_p[p] = ch.row0 + h.row;
        dst_p[p] = ch.b0 + h.m;
        dist_p[p] = std::sqrt(h.d2);
      }
      std::vector<Hit<T>>().swap(hits[c]);
    }
  });
  if (out_dtype != dist.scalar_type()) dist = dist.to(out_dtype);
  return std::make_tuple(src, dst, dist);
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> radius_edges(const at::Tensor& xa,
                                                           const at::Tensor& xb,
                                                           const at::Tensor& ptr_a,
                                                           const at::Tensor& ptr_b, double r,
                                                           int64_t max_neighbors,
                                                           int64_t max_edges) {
  check_feature_tensor(xa, "xa", 2, 2);
  check_feature_tensor(xb, "xb", 2, 2);
  TORCH_CHECK_TYPE(xa.scalar_type() == xb.scalar_type(), "xa and xb must have the same dtype, got ",
                   xa.scalar_type(), " and ", xb.scalar_type());
  check_same_device(xa, "xa", xb, "xb");
  TORCH_CHECK_VALUE(xa.device().is_cpu(), "radius_edges (CPU kernel): xa must be on the CPU, got ",
                    xa.device());
  TORCH_CHECK_VALUE(xa.size(1) == xb.size(1),
                    "xa and xb must have the same number of columns (D), got ", xa.size(1),
                    " and ", xb.size(1));
  check_index_tensor(ptr_a, "ptr_a");
  check_index_tensor(ptr_b, "ptr_b");
  check_same_device(xa, "xa", ptr_a, "ptr_a");
  check_same_device(xa, "xa", ptr_b, "ptr_b");
  TORCH_CHECK_VALUE(ptr_a.numel() == ptr_b.numel(),
                    "ptr_a and ptr_b must have the same length (B+1), got ", ptr_a.numel(),
                    " and ", ptr_b.numel());
  TORCH_CHECK_VALUE(!std::isnan(r) && r >= 0, "r must be >= 0 (and not NaN), got r=", r);
  TORCH_CHECK_VALUE(max_neighbors >= -1, "max_neighbors must be >= 0, or -1 for no limit, got ",
                    max_neighbors);
  TORCH_CHECK_VALUE(max_edges >= -1, "max_edges must be >= 0, or -1 for no limit, got ",
                    max_edges);
  const std::vector<int64_t> pa = read_ptr(ptr_a, "ptr_a", xa.size(0));
  const std::vector<int64_t> pb = read_ptr(ptr_b, "ptr_b", xb.size(0));

  const at::ScalarType ct = compute_type(xa.scalar_type());
  const at::Tensor xa_c = xa.to(ct).contiguous();
  const at::Tensor xb_c = xb.to(ct).contiguous();
  return AT_DISPATCH_FLOATING_TYPES(ct, "radius_edges_cpu", [&] {
    check_finite<scalar_t>(xa_c, "xa");
    check_finite<scalar_t>(xb_c, "xb");
    return radius_forward<scalar_t>(xa_c, xb_c, pa, pb, r, max_neighbors, max_edges,
                                    xa.scalar_type());
  });
}

// ---------------------------------------------------------------------------------------------
// Backward

namespace {

// Stable grouping of positions 0..E-1 by key (keys checked in [0, K)). ptr gets K+1 offsets;
// perm lists the positions of each group in ascending order. If `allow_identity` and the keys
// are already sorted, perm is left empty (identity).
void group_by_key(const int64_t* key, int64_t E, int64_t K, const char* name,
                  std::vector<int64_t>& ptr, std::vector<int64_t>& perm, bool allow_identity) {
  ptr.assign(K + 1, 0);
  bool sorted = true;
  for (int64_t e = 0; e < E; ++e) {
    const int64_t v = key[e];
    TORCH_CHECK_INDEX(v >= 0 && v < K, name, "[", e, "] = ", v, " is out of range [0, ", K, ")");
    if (e > 0 && v < key[e - 1]) sorted = false;
    ++ptr[v + 1];
  }
  for (int64_t i = 0; i < K; ++i) ptr[i + 1] += ptr[i];
  perm.clear();
  if (allow_identity && sorted) return;
  perm.resize(E);
  std::vector<int64_t> cur(ptr.begin(), ptr.end() - 1);
  for (int64_t e = 0; e < E; ++e) perm[cur[key[e]]++] = e;
}

template <typename T>
std::tuple<at::Tensor, at::Tensor> radius_backward(const at::Tensor& g, const at::Tensor& xa,
                                                   const at::Tensor& xb, const at::Tensor& src,
                                                   const at::Tensor& dst,
                                                   const at::Tensor& dist) {
  const int64_t NA = xa.size(0), NB = xb.size(0), D = xa.size(1), E = src.numel();
  const T* g_p = g.data_ptr<T>();
  const T* xa_p = xa.data_ptr<T>();
  const T* xb_p = xb.data_ptr<T>();
  const int64_t* s_p = src.data_ptr<int64_t>();
  const int64_t* d_p = dst.data_ptr<int64_t>();
  const T* dist_p = dist.data_ptr<T>();

  std::vector<int64_t> a_ptr, a_perm, b_ptr, b_perm;
  group_by_key(s_p, E, NA, "src", a_ptr, a_perm, /*allow_identity=*/true);
  group_by_key(d_p, E, NB, "dst", b_ptr, b_perm, /*allow_identity=*/true);

  at::Tensor gxa = at::zeros({NA, D}, xa.options());
  at::Tensor gxb = at::zeros({NB, D}, xb.options());
  T* gxa_p = gxa.data_ptr<T>();
  T* gxb_p = gxb.data_ptr<T>();

  // grad_xa[n] = sum_e coef_e * (xa[n] - xb[dst e]); grad_xb[m] = -sum_e coef_e * (xa[src e] - xb[m])
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(D, 1));
  at::parallel_for(0, NA, grain, [&](int64_t n0, int64_t n1) {
    for (int64_t n = n0; n < n1; ++n) {
      T* acc = gxa_p + n * D;
      const T* a = xa_p + n * D;
      for (int64_t p = a_ptr[n]; p < a_ptr[n + 1]; ++p) {
        const int64_t e = a_perm.empty() ? p : a_perm[p];
        if (dist_p[e] == T(0)) continue;
        const T coef = g_p[e] / dist_p[e];
        const T* bv = xb_p + d_p[e] * D;
        for (int64_t d = 0; d < D; ++d) acc[d] += coef * (a[d] - bv[d]);
      }
    }
  });
  at::parallel_for(0, NB, grain, [&](int64_t m0, int64_t m1) {
    for (int64_t m = m0; m < m1; ++m) {
      T* acc = gxb_p + m * D;
      const T* bv = xb_p + m * D;
      for (int64_t p = b_ptr[m]; p < b_ptr[m + 1]; ++p) {
        const int64_t e = b_perm.empty() ? p : b_perm[p];
        if (dist_p[e] == T(0)) continue;
        const T coef = g_p[e] / dist_p[e];
        const T* a = xa_p + s_p[e] * D;
        for (int64_t d = 0; d < D; ++d) acc[d] -= coef * (a[d] - bv[d]);
      }
    }
  });
  return std::make_tuple(gxa, gxb);
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> radius_edges_backward(const at::Tensor& grad_dist,
                                                         const at::Tensor& xa,
                                                         const at::Tensor& xb,
                                                         const at::Tensor& src,
                                                         const at::Tensor& dst,
                                                         const at::Tensor& dist) {
  check_feature_tensor(grad_dist, "grad_dist", 1, 1);
  check_feature_tensor(xa, "xa", 2, 2);
  check_feature_tensor(xb, "xb", 2, 2);
  check_feature_tensor(dist, "dist", 1, 1);
  check_index_tensor(src, "src");
  check_index_tensor(dst, "dst");
  TORCH_CHECK_TYPE(xa.scalar_type() == xb.scalar_type(), "xa and xb must have the same dtype, got ",
                   xa.scalar_type(), " and ", xb.scalar_type());
  check_same_device(xa, "xa", xb, "xb");
  check_same_device(xa, "xa", grad_dist, "grad_dist");
  check_same_device(xa, "xa", dist, "dist");
  check_same_device(xa, "xa", src, "src");
  check_same_device(xa, "xa", dst, "dst");
  TORCH_CHECK_VALUE(xa.device().is_cpu(),
                    "radius_edges_backward (CPU kernel): xa must be on the CPU, got ", xa.device());
  TORCH_CHECK_VALUE(xa.size(1) == xb.size(1),
                    "xa and xb must have the same number of columns (D), got ", xa.size(1),
                    " and ", xb.size(1));
  const int64_t E = src.numel();
  TORCH_CHECK_VALUE(dst.numel() == E && dist.numel() == E && grad_dist.numel() == E,
                    "src, dst, dist and grad_dist must have the same length, got ", E, ", ",
                    dst.numel(), ", ", dist.numel(), ", ", grad_dist.numel());
  const at::ScalarType ct = compute_type(xa.scalar_type());
  const at::Tensor g_c = grad_dist.to(ct).contiguous();
  const at::Tensor xa_c = xa.to(ct).contiguous();
  const at::Tensor xb_c = xb.to(ct).contiguous();
  const at::Tensor dist_c = dist.to(ct).contiguous();
  const at::Tensor src_c = src.to(at::kLong).contiguous();
  const at::Tensor dst_c = dst.to(at::kLong).contiguous();
  at::Tensor gxa, gxb;
  AT_DISPATCH_FLOATING_TYPES(ct, "radius_edges_backward_cpu", [&] {
    std::tie(gxa, gxb) = radius_backward<scalar_t>(g_c, xa_c, xb_c, src_c, dst_c, dist_c);
  });
  if (gxa.scalar_type() != xa.scalar_type()) {
    gxa = gxa.to(xa.scalar_type());
    gxb = gxb.to(xb.scalar_type());
  }
  return std::make_tuple(gxa, gxb);
}

}  // namespace cpu
}  // namespace eswn_ops

TORCH_LIBRARY_IMPL(eswn_ops, CPU, m) {
  m.impl("radius_edges", &eswn_ops::cpu::radius_edges);
  m.impl("radius_edges_backward", &eswn_ops::cpu::radius_edges_backward);
}
