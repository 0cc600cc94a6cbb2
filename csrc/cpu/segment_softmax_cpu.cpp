// CPU kernels of segment_softmax and segment_softmax_backward, plain and log variant
// (docs/kernel_contract.md, eswn_ops/reference.py::_segment_softmax).
//
// Forward, per segment and channel, three walks over the segment's (cache-hot) rows:
//   1. m = max (NaN propagates, as scatter_reduce("amax")); m = 0 where m is not finite, as in
//      the reference, so an all -inf channel gives NaN like it and a NaN gives NaN.
//   2. den = sum exp(x - m) in acc_t, in segment order; softmax stores exp(x - m) in out.
//   3. softmax: out = exp(x - m) / den;  log: out = (x - m) - log(den).
// Backward, per segment: one reduction then one elementwise walk:
//   softmax: grad_x = out * (grad_out - sum_seg(grad_out * out))
//   log:     grad_x = grad_out - exp(out) * sum_seg(grad_out)
// Rows in no segment (only possible when perm is given and is not onto) get 0, cleared after
// the kernel by zero_unmapped_rows (the output is not zero-filled first).
// The backward's exp(out) is computed by at::exp beforehand (vectorised); the forward's
// exp(x - max) needs the per-segment shift and uses std::exp in the kernel.
//
// float32 on a CPU with AVX2+FMA (picked at run time; the build targets the baseline ISA) takes
// the *_f32_avx2 kernels instead: the same walks, 8 channels per ymm (the last partial block
// masked), with exp from exp8_f32 (Cody-Waite reduction by ln2, degree-6 polynomial, 2^n applied
// in two halves so overflow gives inf and underflow gradual zeros; error about 1 ulp; NaN
// propagates), and the log backward computes exp(out) in place of the at::exp pass. The x rows of
// the next positions are prefetched when perm is given. Per element the arithmetic does not depend
// on the thread count. ESWN_OPS_CPU_BASELINE=1 in the environment forces the baseline path.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <memory>
#include <type_traits>
#include <vector>


#include "cpu/reducer.h"
#include "cpu/x86_dispatch.h"
#include "eswn_ops/checks.h"

namespace eswn_ops {
namespace cpu {


namespace {

// perm given: a row that no position maps to (perm not onto) is in no segment and must be 0;
// every other row is written by the kernel. Cheaper than zero-filling the whole output first
// (one byte a row, and normally nothing to clear). Runs after the kernel, which has range-checked
// every perm entry (out-of-range entries are skipped here all the same).
void zero_unmapped_rows(const at::Tensor& perm, at::Tensor& out) {
  const int64_t E = out.size(0);
  if (E == 0) return;
  const size_t row_bytes = static_cast<size_t>(out.size(1)) * out.element_size();
  std::unique_ptr<std::atomic<uint8_t>[]> seen(new std::atomic<uint8_t>[E]());
  std::atomic<uint8_t>* sd = seen.get();
  dispatch_index(perm.scalar_type(), "perm", [&](auto tag) {
    using perm_t = decltype(tag);
    const perm_t* pd = perm.data_ptr<perm_t>();
    at::parallel_for(0, E, 65536, [&](int64_t p0, int64_t p1) {
      for (int64_t p = p0; p < p1; ++p) {
        const int64_t r = static_cast<int64_t>(pd[p]);
        if (r >= 0 && r < E) sd[r].store(1, std::memory_order_relaxed);
      }
    });
  });
  char* od = static_cast<char*>(out.data_ptr());
  at::parallel_for(0, E, 65536, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      if (sd[r].load(std::memory_order_relaxed) == 0) std::memset(od + r * row_bytes, 0, row_bytes);
    }
  });
}

#ifdef ESWN_X86_SIMD
// exp of 8 floats. x is clamped to [-104, 89] (exp(-104) rounds to 0, exp(89) overflows to inf);
// n = round(x / ln2), r = x - n*ln2 (two-part ln2, exact first product), exp(r) by the Cephes
// degree-6 polynomial on |r| <= ln2/2, then * 2^(n - n/2) * 2^(n/2) (each factor a normal float).
ESWN_AVX2 __m256 exp8_f32(__m256 x) {
  const __m256 nan_mask = _mm256_cmp_ps(x, x, _CMP_UNORD_Q);
  __m256 v = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-104.f)), _mm256_set1_ps(89.f));
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(v, _mm256_set1_ps(1.44269504088896341f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), v);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 p = _mm256_set1_ps(1.9875691500e-4f);
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.3981999507e-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.3334519073e-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.1665795894e-2f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.6666665459e-1f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.0000001201e-1f));
  p = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.f)));
  const __m256i ni = _mm256_cvtps_epi32(n);
  const __m256i n1 = _mm256_srai_epi32(ni, 1);
  const __m256i n2 = _mm256_sub_epi32(ni, n1);
  const __m256i bias = _mm256_set1_epi32(127);
  const __m256 s1 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(n1, bias), 23));
  const __m256 s2 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(n2, bias), 23));
  p = _mm256_mul_ps(_mm256_mul_ps(p, s1), s2);
  return _mm256_blendv_ps(p, x, nan_mask);
}

// Lane mask for the last channel block (c0 + 8 > C).
ESWN_AVX2 __m256i tail_mask(int64_t n) {
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int32_t>(n)), lane);
}
ESWN_AVX2 __m256 load8(const float* p, bool full, __m256i mask) {
  return full ? _mm256_loadu_ps(p) : _mm256_maskload_ps(p, mask);
}
ESWN_AVX2 void store8(float* p, __m256 v, bool full, __m256i mask) {
  if (full) {
    _mm256_storeu_ps(p, v);
  } else {
    _mm256_maskstore_ps(p, mask, v);
  }
}

template <int RW = 0, typename Rows>
ESWN_AVX2 void prefetch_row(const Rows& rows, const float* xd, int64_t q, int64_t E, int64_t C) {
  if (!std::is_same<Rows, IdentityRows>::value && q < E) {
    const uintptr_t a = reinterpret_cast<uintptr_t>(xd) +
                        static_cast<uintptr_t>(rows.unchecked(q)) * static_cast<uintptr_t>(C) *
                            sizeof(float);
    __builtin_prefetch(reinterpret_cast<const void*>(a), RW, 3);
  }
}

// Forward, segments [s0, s1). mbuf, dbuf: scratch of CP = C rounded up to 8 floats.
template <typename Seg, typename Rows>
__attribute__((target("avx2,fma"))) void softmax_f32_avx2(const Seg& seg, const Rows& rows,
                                                          const float* xd, float* od, int64_t C,
                                                          int64_t E, bool log, float* m,
                                                          float* den, int64_t s0, int64_t s1) {
  constexpr int64_t kAhead = 8;
  const __m256i tmask = tail_mask(C % 8 == 0 ? 8 : C % 8);
  const __m256 zero = _mm256_setzero_ps();
  for (int64_t s = s0; s < s1; ++s) {
    int64_t b, e;
    seg.bounds(s, b, e);
    if (b == e) continue;
    for (int64_t q = b; q < std::min(e, b + kAhead); ++q) {
      prefetch_row(rows, xd, q, E, C);
      prefetch_row<1>(rows, od, q, E, C);
    }
    // 1. shift: max, NaN propagating; 0 where not finite. (perm entries checked here)
    {
      const float* xr = xd + rows(b) * C;
      for (int64_t c = 0; c < C; c += 8) _mm256_storeu_ps(m + c, load8(xr + c, c + 8 <= C, tmask));
    }
    for (int64_t p = b + 1; p < e; ++p) {
      prefetch_row(rows, xd, p + kAhead, E, C);
      prefetch_row<1>(rows, od, p + kAhead, E, C);
      const float* xr = xd + rows(p) * C;
      for (int64_t c = 0; c < C; c += 8) {
        const __m256 a = load8(xr + c, c + 8 <= C, tmask);
        const __m256 bm = _mm256_loadu_ps(m + c);
        const __m256 take = _mm256_or_ps(_mm256_cmp_ps(a, bm, _CMP_GT_OQ),
                                         _mm256_cmp_ps(a, a, _CMP_UNORD_Q));
        _mm256_storeu_ps(m + c, _mm256_blendv_ps(bm, a, take));
      }
    }
    for (int64_t c = 0; c < C; c += 8) {
      const __m256 v = _mm256_loadu_ps(m + c);
      const __m256 finite = _mm256_cmp_ps(_mm256_sub_ps(v, v), zero, _CMP_EQ_OQ);
      _mm256_storeu_ps(m + c, _mm256_and_ps(v, finite));
      _mm256_storeu_ps(den + c, zero);
    }
    // 2. denominator, segment order; softmax keeps exp(x - m) in out.
    for (int64_t p = b; p < e; ++p) {
      const int64_t row = rows.unchecked(p);
      const float* xr = xd + row * C;
      float* o = od + row * C;
      for (int64_t c = 0; c < C; c += 8) {
        const bool full = c + 8 <= C;
        const __m256 ex = exp8_f32(_mm256_sub_ps(load8(xr + c, full, tmask), _mm256_loadu_ps(m + c)));
        _mm256_storeu_ps(den + c, _mm256_add_ps(_mm256_loadu_ps(den + c), ex));
        if (!log) store8(o + c, ex, full, tmask);
      }
    }
    // 3. normalise
    if (log) {
      for (int64_t c = 0; c < C; ++c) den[c] = std::log(den[c]);
      for (int64_t p = b; p < e; ++p) {
        const int64_t row = rows.unchecked(p);
        const float* xr = xd + row * C;
        float* o = od + row * C;
        for (int64_t c = 0; c < C; c += 8) {
          const bool full = c + 8 <= C;
          const __m256 v = _mm256_sub_ps(load8(xr + c, full, tmask), _mm256_loadu_ps(m + c));
          store8(o + c, _mm256_sub_ps(v, _mm256_loadu_ps(den + c)), full, tmask);
        }
      }
    } else {
      for (int64_t p = b; p < e; ++p) {
        float* o = od + rows.unchecked(p) * C;
        for (int64_t c = 0; c < C; c += 8) {
          const bool full = c + 8 <= C;
          store8(o + c, _mm256_div_ps(load8(o + c, full, tmask), _mm256_loadu_ps(den + c)), full,
                 tmask);
        }
      }
    }
  }
}

// Backward, segments [s0, s1). sum: scratch of CP floats.
template <typename Seg, typename Rows>
__attribute__((target("avx2,fma"))) void softmax_backward_f32_avx2(
    const Seg& seg, const Rows& rows, const float* gd, const float* yd, float* gxd, int64_t C,
    int64_t E, bool log, float* sum, int64_t s0, int64_t s1) {
  constexpr int64_t kAhead = 8;
  const __m256i tmask = tail_mask(C % 8 == 0 ? 8 : C % 8);
  for (int64_t s = s0; s < s1; ++s) {
    int64_t b, e;
    seg.bounds(s, b, e);
    if (b == e) continue;
    for (int64_t c = 0; c < C; c += 8) _mm256_storeu_ps(sum + c, _mm256_setzero_ps());
    for (int64_t q = b; q < std::min(e, b + kAhead); ++q) {
      prefetch_row(rows, gd, q, E, C);
      prefetch_row(rows, yd, q, E, C);
      prefetch_row<1>(rows, gxd, q, E, C);
    }
    // sum_seg(grad_out) (log) or sum_seg(grad_out * out), in segment order
    for (int64_t p = b; p < e; ++p) {
      prefetch_row(rows, gd, p + kAhead, E, C);
      prefetch_row(rows, yd, p + kAhead, E, C);
      prefetch_row<1>(rows, gxd, p + kAhead, E, C);
      const int64_t row = rows(p);
      const float* g = gd + row * C;
      const float* y = yd + row * C;
      for (int64_t c = 0; c < C; c += 8) {
        const bool full = c + 8 <= C;
        __m256 t = load8(g + c, full, tmask);
        if (!log) t = _mm256_mul_ps(t, load8(y + c, full, tmask));
        _mm256_storeu_ps(sum + c, _mm256_add_ps(_mm256_loadu_ps(sum + c), t));
      }
    }
    for (int64_t p = b; p < e; ++p) {
      const int64_t row = rows.unchecked(p);
      const float* g = gd + row * C;
      const float* y = yd + row * C;
      float* gx = gxd + row * C;
      for (int64_t c = 0; c < C; c += 8) {
        const bool full = c + 8 <= C;
        const __m256 gv = load8(g + c, full, tmask);
        const __m256 yv = load8(y + c, full, tmask);
        const __m256 sv = _mm256_loadu_ps(sum + c);
        // log: g - exp(out) * sum;  softmax: out * (g - sum)
        const __m256 r = log ? _mm256_sub_ps(gv, _mm256_mul_ps(exp8_f32(yv), sv))
                             : _mm256_mul_ps(yv, _mm256_sub_ps(gv, sv));
        store8(gx + c, r, full, tmask);
      }
    }
  }
}
#undef ESWN_AVX2
#endif  // ESWN_X86_SIMD

}  // namespace

at::Tensor segment_softmax_cpu(const at::Tensor& x_in, const at::Tensor& ptr_in,
                               const c10::optional<at::Tensor>& perm_in, bool log) {
  check_feature_tensor(x_in, "x", 2, 2);
  const SegmentInputs in = prepare_segments(x_in, ptr_in, perm_in);
  const at::Tensor& x = in.x;
  const at::Tensor& ptr = in.ptr;
  const c10::optional<at::Tensor>& perm = in.perm;
  const int64_t E = in.E, C = in.C, S = in.S;
  at::Tensor out = at::empty_like(x);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(),
                                  "segment_softmax_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    // exp(x - m) can be stored in out and reused only when out holds acc_t exactly.
    constexpr bool store_exp = std::is_same<acc_t, scalar_t>::value;
    const scalar_t* xd = x.data_ptr<scalar_t>();
    scalar_t* od = out.data_ptr<scalar_t>();
#ifdef ESWN_X86_SIMD
    if (std::is_same<scalar_t, float>::value && use_avx2_fma()) {
      const float* xf = reinterpret_cast<const float*>(xd);
      float* of = reinterpret_cast<float*>(od);
      with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
        at::parallel_for(0, S, segment_grain(E, S, 4 * C), [&](int64_t s0, int64_t s1) {
          const size_t CP = static_cast<size_t>((C + 7) / 8 * 8);
          std::vector<float> scratch(2 * CP);
          softmax_f32_avx2(seg, rows, xf, of, C, E, log, scratch.data(), scratch.data() + CP, s0,
                           s1);
        });
      });
      return;
    }
#endif
    with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
      at::parallel_for(0, S, segment_grain(E, S, 4 * C), [&](int64_t s0, int64_t s1) {
        std::vector<acc_t> mbuf(static_cast<size_t>(C)), dbuf(static_cast<size_t>(C));
        acc_t* __restrict m = mbuf.data();
        acc_t* __restrict den = dbuf.data();
        for (int64_t s = s0; s < s1; ++s) {
          int64_t b, e;
          seg.bounds(s, b, e);
          if (b == e) continue;
          // 1. shift (perm entries are range-checked here, the first read)
          MaxValueReducer<acc_t>::init(m, xd + rows(b) * C, C);
          for (int64_t p = b + 1; p < e; ++p) MaxValueReducer<acc_t>::update(m, xd + rows(p) * C, C);
          for (int64_t c = 0; c < C; ++c) m[c] = std::isfinite(m[c]) ? m[c] : acc_t(0);
          // 2. denominator
          SumReducer<acc_t>::init(den, C);
          for (int64_t p = b; p < e; ++p) {
            const int64_t row = rows.unchecked(p);
            const scalar_t* __restrict xr = xd + row * C;
            scalar_t* __restrict o = od + row * C;
            for (int64_t c = 0; c < C; ++c) {
              const acc_t ex = std::exp(static_cast<acc_t>(xr[c]) - m[c]);
              den[c] += ex;
              if (store_exp && !log) o[c] = static_cast<scalar_t>(ex);
            }
          }
          // 3. normalise
          if (log) {
            for (int64_t c = 0; c < C; ++c) den[c] = std::log(den[c]);
            for (int64_t p = b; p < e; ++p) {
              const int64_t row = rows.unchecked(p);
              const scalar_t* __restrict xr = xd + row * C;
              scalar_t* __restrict o = od + row * C;
              for (int64_t c = 0; c < C; ++c)
                o[c] = static_cast<scalar_t>((static_cast<acc_t>(xr[c]) - m[c]) - den[c]);
            }
          } else {
            for (int64_t p = b; p < e; ++p) {
              const int64_t row = rows.unchecked(p);
              const scalar_t* __restrict xr = xd + row * C;
              scalar_t* __restrict o = od + row * C;
              for (int64_t c = 0; c < C; ++c) {
                const acc_t ex = store_exp ? static_cast<acc_t>(o[c])
                                           : std::exp(static_cast<acc_t>(xr[c]) - m[c]);
                o[c] = static_cast<scalar_t>(ex / den[c]);
              }
            }
          }
        }
      });
    });
  });
  if (perm.has_value()) zero_unmapped_rows(*perm, out);
  return out;
}

at::Tensor segment_softmax_backward_cpu(const at::Tensor& grad_out_in, const at::Tensor& out_in,
                                        const at::Tensor& ptr_in,
                                        const c10::optional<at::Tensor>& perm_in, bool log) {
  check_feature_tensor(out_in, "out", 2, 2);
  check_feature_tensor(grad_out_in, "grad_out", 2, 2);
  check_same_dtype(out_in, "out", grad_out_in, "grad_out");
  check_same_device(out_in, "out", grad_out_in, "grad_out");
  TORCH_CHECK_VALUE(grad_out_in.sizes() == out_in.sizes(), "grad_out must have the shape of out (",
                    out_in.sizes(), "), got ", grad_out_in.sizes());
  const SegmentInputs in = prepare_segments(out_in, ptr_in, perm_in);
  const at::Tensor grad_out = grad_out_in.contiguous();
  const at::Tensor& out = in.x;
  const at::Tensor& ptr = in.ptr;
  const c10::optional<at::Tensor>& perm = in.perm;
  const int64_t E = in.E, C = in.C, S = in.S;
  at::Tensor grad_x = at::empty_like(out);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, out.scalar_type(),
                                  "segment_softmax_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* gd = grad_out.data_ptr<scalar_t>();
    const scalar_t* yd = out.data_ptr<scalar_t>();
#ifdef ESWN_X86_SIMD
    if (std::is_same<scalar_t, float>::value && use_avx2_fma()) {
      const float* gf = reinterpret_cast<const float*>(gd);
      const float* yf = reinterpret_cast<const float*>(yd);
      float* gxf = reinterpret_cast<float*>(grad_x.data_ptr<scalar_t>());
      with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
        at::parallel_for(0, S, segment_grain(E, S, 3 * C), [&](int64_t s0, int64_t s1) {
          std::vector<float> sum(static_cast<size_t>((C + 7) / 8 * 8));
          softmax_backward_f32_avx2(seg, rows, gf, yf, gxf, C, E, log, sum.data(), s0, s1);
        });
      });
      return;
    }
#endif
    // log: exp(out) through ATen's exp, which is SIMD-vectorised (this file is built for the
    // baseline ISA, where a scalar exp per element dominates the whole op), in acc_t.
    at::Tensor prob;
    if (log) prob = at::exp(out.to(c10::CppTypeToScalarType<acc_t>::value));
    const acc_t* pd = log ? prob.data_ptr<acc_t>() : nullptr;
    scalar_t* gxd = grad_x.data_ptr<scalar_t>();
    with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
      at::parallel_for(0, S, segment_grain(E, S, 3 * C), [&](int64_t s0, int64_t s1) {
        std::vector<acc_t> sbuf(static_cast<size_t>(C));
        acc_t* __restrict sum = sbuf.data();
        for (int64_t s = s0; s < s1; ++s) {
          int64_t b, e;
          seg.bounds(s, b, e);
          if (b == e) continue;
          SumReducer<acc_t>::init(sum, C);
          if (log) {
            for (int64_t p = b; p < e; ++p) SumReducer<acc_t>::update(sum, gd + rows(p) * C, C);
            for (int64_t p = b; p < e; ++p) {
              const int64_t row = rows.unchecked(p);
              const scalar_t* __restrict g = gd + row * C;
              const acc_t* __restrict pr = pd + row * C;
              scalar_t* __restrict gx = gxd + row * C;
              for (int64_t c = 0; c < C; ++c)
                gx[c] = static_cast<scalar_t>(static_cast<acc_t>(g[c]) - pr[c] * sum[c]);
            }
          } else {
            for (int64_t p = b; p < e; ++p) {
              const int64_t row = rows(p);
              const scalar_t* __restrict g = gd + row * C;
              const scalar_t* __restrict y = yd + row * C;
              for (int64_t c = 0; c < C; ++c)
                sum[c] += static_cast<acc_t>(g[c]) * static_cast<acc_t>(y[c]);
            }
            for (int64_t p = b; p < e; ++p) {
              const int64_t row = rows.unchecked(p);
              const scalar_t* __restrict g = gd + row * C;
              const scalar_t* __restrict y = yd + row * C;
              scalar_t* __restrict gx = gxd + row * C;
              for (int64_t c = 0; c < C; ++c)
                gx[c] = static_cast<scalar_t>(static_cast<acc_t>(y[c]) *
                                              (static_cast<acc_t>(g[c]) - sum[c]));
            }
          }
        }
      });
    });
  });
  if (perm.has_value()) zero_unmapped_rows(*perm, grad_x);
  return grad_x;
}

}  // namespace cpu
}  // namespace eswn_ops

TORCH_LIBRARY_IMPL(eswn_ops, CPU, m) {
  m.impl("segment_softmax", &eswn_ops::cpu::segment_softmax_cpu);
  m.impl("segment_softmax_backward", &eswn_ops::cpu::segment_softmax_backward_cpu);
}
