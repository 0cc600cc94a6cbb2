// CPU kernels of linear_segment_max and linear_segment_max_backward (docs/kernel_contract.md).
//
// Forward: segment_max of y = x @ weight.T + bias without materialising y (E, Cmid). While a
// segment is walked, each row's Cmid outputs are computed into a per-thread buffer, in acc_t, as
// (sum_k x[e,k] * weight[c,k]) + bias[c] with k ascending, then fed to MaxReducer. The weight is
// transposed once to (Cin, Cmid) so the innermost loop runs over contiguous output channels
// (vectorised: y[:] += x[e,k] * wT[k,:]).
//
// float32 on a CPU with AVX2+FMA (picked at run time; the build itself targets the baseline ISA)
// takes linear_max_f32_avx2 instead: the weight is transposed and zero-padded to (Cin, CmP),
// CmP = Cmid rounded up to 8 lanes, and output channels are handled 32 at a time (4 ymm). For
// each row, y = fma(x[e,k], wT[k,:], y) for k ascending starting from y = bias (one rounding per
// k), and the running max/argmax of the segment stays in registers (same select rule as
// MaxReducer). Rows go two at a time (independent FMA chains), still updated in segment order;
// with perm the x rows a few positions ahead are prefetched. The per-row arithmetic does not
// depend on the thread count; it differs from the baseline path by the FMA rounding only.
// ESWN_OPS_CPU_BASELINE=1 in the environment forces the baseline path (for testing).
//
// Backward, in one pass over (s, c) with arg[s,c] = e >= 0 and g = grad_out[s,c]:
//   grad_x[e,:] += g * weight[c,:]     (e lies in segment s only, so tasks over disjoint segment
//                                       ranges write disjoint rows)
//   grad_weight[c,:] += g * x[e,:], grad_bias[c] += g
// grad_weight/grad_bias are summed per chunk of segments into a private partial, then the
// partials are added in chunk order. The chunking depends on the shapes only (never on the
// thread count), so the result is bit-identical for any number of threads.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdlib>
#include <type_traits>
#include <vector>

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define ESWN_LSM_AVX2 1
#include <immintrin.h>
#endif

#include "cpu/reducer.h"
#include "eswn_ops/checks.h"

namespace eswn_ops {
namespace cpu {

namespace {

void check_linear_params(const at::Tensor& x, const at::Tensor& weight) {
  check_feature_tensor(weight, "weight", 2, 2);
  check_same_dtype(x, "x", weight, "weight");
  check_same_device(x, "x", weight, "weight");
  TORCH_CHECK_VALUE(weight.size(1) == x.size(1), "weight must have shape (Cmid, Cin) with Cin == ",
                    "x.size(1) (", x.size(1), "), got ", weight.sizes());
}

inline int64_t divup(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Segments [s0, s1) of linear_segment_max. CM > 0: Cmid == CM known at compile time; 0: any.
template <int CM, typename Seg, typename Rows, typename scalar_t, typename acc_t>
void linear_max_segments(const Seg& seg, const Rows& rows, const scalar_t* xd, const acc_t* wd,
                         const acc_t* bd, scalar_t* od, int64_t* ad, int64_t Cin,
                         int64_t Cmid_rt, int64_t s0, int64_t s1) {
  const int64_t Cmid = CM > 0 ? CM : Cmid_rt;
  std::vector<acc_t> ybuf(static_cast<size_t>(Cmid));
  std::vector<acc_t> best(static_cast<size_t>(Cmid));
  std::vector<int32_t> pos(static_cast<size_t>(Cmid));
  acc_t* __restrict y = ybuf.data();
  // y = (sum_k x[row,k] * weight[:,k]) + bias, k ascending; wd is weight transposed (Cin, Cmid).
  const auto row_values = [&](int64_t row) -> const acc_t* {
    const scalar_t* __restrict xr = xd + row * Cin;
    acc_t acc[CM > 0 ? CM : 1];
    acc_t* __restrict yy = CM > 0 ? acc : y;
    for (int64_t c = 0; c < Cmid; ++c) yy[c] = acc_t(0);
    for (int64_t k = 0; k < Cin; ++k) {
      const acc_t xk = static_cast<acc_t>(xr[k]);
      const acc_t* __restrict wk = wd + k * Cmid;
      for (int64_t c = 0; c < Cmid; ++c) yy[c] += xk * wk[c];
    }
    for (int64_t c = 0; c < Cmid; ++c) y[c] = yy[c] + bd[c];
    return y;
  };
  for (int64_t s = s0; s < s1; ++s) {
    int64_t b, e;
    seg.bounds(s, b, e);
    scalar_t* o = od + s * Cmid;
    int64_t* a = ad + s * Cmid;
    if (reduce_segment_argmax<acc_t>(b, e, rows, row_values, best.data(), pos.data(), a, Cmid)) {
      for (int64_t c = 0; c < Cmid; ++c) o[c] = static_cast<scalar_t>(best[c]);
    } else {
      for (int64_t c = 0; c < Cmid; ++c) {
        o[c] = scalar_t(0);
        a[c] = -1;
      }
    }
  }
}


#ifdef ESWN_LSM_AVX2
bool use_avx2_fma() {
  static const bool ok = [] {
    const char* env = std::getenv("ESWN_OPS_CPU_BASELINE");
    if (env != nullptr && env[0] == '1') return false;
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  }();
  return ok;
}

#define ESWN_AVX2 __attribute__((target("avx2,fma"), always_inline)) inline

// y[j] (lanes 8j..8j+7 of this 32-channel chunk) = bias + sum_k x[k] * w[k, :], k ascending.
template <int NB>
ESWN_AVX2 void lin_row_f32(const float* __restrict xr, const float* __restrict w,
                           const float* __restrict bias, int64_t Cin, int64_t CmP, __m256* y) {
  for (int j = 0; j < NB; ++j) y[j] = _mm256_loadu_ps(bias + 8 * j);
  for (int64_t k = 0; k < Cin; ++k) {
    const __m256 xk = _mm256_broadcast_ss(xr + k);
    const float* __restrict wk = w + k * CmP;
    for (int j = 0; j < NB; ++j) y[j] = _mm256_fmadd_ps(xk, _mm256_loadu_ps(wk + 8 * j), y[j]);
  }
}

// Two rows at once (two independent FMA chains per lane block).
template <int NB>
ESWN_AVX2 void lin_row2_f32(const float* __restrict x0, const float* __restrict x1,
                            const float* __restrict w, const float* __restrict bias, int64_t Cin,
                            int64_t CmP, __m256* y0, __m256* y1) {
  for (int j = 0; j < NB; ++j) y0[j] = y1[j] = _mm256_loadu_ps(bias + 8 * j);
  for (int64_t k = 0; k < Cin; ++k) {
    const __m256 a = _mm256_broadcast_ss(x0 + k);
    const __m256 b = _mm256_broadcast_ss(x1 + k);
    const float* __restrict wk = w + k * CmP;
    for (int j = 0; j < NB; ++j) {
      const __m256 wv = _mm256_loadu_ps(wk + 8 * j);
      y0[j] = _mm256_fmadd_ps(a, wv, y0[j]);
      y1[j] = _mm256_fmadd_ps(b, wv, y1[j]);
    }
  }
}

// MaxReducer's rule: take a iff a > best, or a is NaN and best is not.
ESWN_AVX2 void max_update_f32(__m256& best, __m256i& pos, __m256 a, __m256 idx) {
  const __m256 gt = _mm256_cmp_ps(a, best, _CMP_GT_OQ);
  const __m256 a_nan = _mm256_cmp_ps(a, a, _CMP_UNORD_Q);
  const __m256 b_num = _mm256_cmp_ps(best, best, _CMP_ORD_Q);
  const __m256 take = _mm256_or_ps(gt, _mm256_and_ps(a_nan, b_num));
  best = _mm256_blendv_ps(best, a, take);
  pos = _mm256_castps_si256(_mm256_blendv_ps(_mm256_castsi256_ps(pos), idx, take));
}

template <typename Rows>
ESWN_AVX2 const float* row_ptr_f32(const Rows& rows, const float* xd, int64_t p, int64_t Cin) {
  return xd + rows(p) * Cin;
}

// Prefetch the x row of position q (perm only; identity rows stream in order). The perm entry is
// not range-checked here: a prefetch never faults, and the address is formed as an integer.
template <typename Rows>
ESWN_AVX2 void prefetch_row(const Rows& rows, const float* xd, int64_t q, int64_t E, int64_t Cin) {
  if (!std::is_same<Rows, IdentityRows>::value && q < E) {
    const uintptr_t a = reinterpret_cast<uintptr_t>(xd) +
                        static_cast<uintptr_t>(rows.unchecked(q)) * static_cast<uintptr_t>(Cin) *
                            sizeof(float);
    __builtin_prefetch(reinterpret_cast<const void*>(a), 0, 3);
  }
}

// Max/argmax over positions [b, e) (non-empty, e - b <= INT32_MAX) of the NB*8 channels of one
// chunk; writes the chunk's best values and positions (relative to b) to bbuf / pbuf.
template <int NB, typename Rows>
ESWN_AVX2 void lin_max_chunk_f32(const Rows& rows, int64_t b, int64_t e, const float* xd,
                                 const float* w, const float* bias, int64_t Cin, int64_t CmP,
                                 int64_t E, float* bbuf, int32_t* pbuf) {
  constexpr int64_t kAhead = 12;
  __m256 best[NB], y0[NB], y1[NB];
  __m256i pos[NB];
  for (int64_t q = b; q < std::min(e, b + kAhead); ++q) prefetch_row(rows, xd, q, E, Cin);
  lin_row_f32<NB>(row_ptr_f32(rows, xd, b, Cin), w, bias, Cin, CmP, best);
  for (int j = 0; j < NB; ++j) pos[j] = _mm256_setzero_si256();
  int64_t p = b + 1;
  for (; p + 1 < e; p += 2) {
    prefetch_row(rows, xd, p + kAhead, E, Cin);
    prefetch_row(rows, xd, p + kAhead + 1, E, Cin);
    const float* x0 = row_ptr_f32(rows, xd, p, Cin);
    const float* x1 = row_ptr_f32(rows, xd, p + 1, Cin);
    lin_row2_f32<NB>(x0, x1, w, bias, Cin, CmP, y0, y1);
    const __m256 i0 = _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int32_t>(p - b)));
    const __m256 i1 = _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int32_t>(p + 1 - b)));
    for (int j = 0; j < NB; ++j) {
      max_update_f32(best[j], pos[j], y0[j], i0);
      max_update_f32(best[j], pos[j], y1[j], i1);
    }
  }
  if (p < e) {
    lin_row_f32<NB>(row_ptr_f32(rows, xd, p, Cin), w, bias, Cin, CmP, y0);
    const __m256 i0 = _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int32_t>(p - b)));
    for (int j = 0; j < NB; ++j) max_update_f32(best[j], pos[j], y0[j], i0);
  }
  for (int j = 0; j < NB; ++j) {
    _mm256_storeu_ps(bbuf + 8 * j, best[j]);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(pbuf + 8 * j), pos[j]);
  }
}

// Segments [s0, s1), float32. wp: weight transposed and zero-padded, (Cin, CmP); bp: bias padded.
template <typename Seg, typename Rows>
__attribute__((target("avx2,fma"))) void linear_max_f32_avx2(
    const Seg& seg, const Rows& rows, const float* xd, const float* wp, const float* bp,
    float* od, int64_t* ad, int64_t Cin, int64_t Cmid, int64_t CmP, int64_t E, int64_t s0,
    int64_t s1) {
  alignas(32) float bbuf[32];
  alignas(32) int32_t pbuf[32];
  for (int64_t s = s0; s < s1; ++s) {
    int64_t b, e;
    seg.bounds(s, b, e);
    float* o = od + s * Cmid;
    int64_t* a = ad + s * Cmid;
    if (b == e) {
      for (int64_t c = 0; c < Cmid; ++c) {
        o[c] = 0.f;
        a[c] = -1;
      }
      continue;
    }
    for (int64_t c0 = 0; c0 < CmP; c0 += 32) {
      const float* w = wp + c0;
      const float* bias = bp + c0;
      switch (std::min<int64_t>(4, (CmP - c0) / 8)) {
        case 1: lin_max_chunk_f32<1>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf); break;
        case 2: lin_max_chunk_f32<2>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf); break;
        case 3: lin_max_chunk_f32<3>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf); break;
        default: lin_max_chunk_f32<4>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf);
      }
      const int64_t n = std::min<int64_t>(32, Cmid - c0);
      for (int64_t j = 0; j < n; ++j) {
        o[c0 + j] = bbuf[j];
        a[c0 + j] = rows.unchecked(b + pbuf[j]);
      }
    }
  }
}
#undef ESWN_AVX2
#endif  // ESWN_LSM_AVX2

}  // namespace

std::tuple<at::Tensor, at::Tensor> linear_segment_max_cpu(
    const at::Tensor& x_in, const at::Tensor& weight_in, const at::Tensor& bias_in,
    const at::Tensor& ptr_in, const c10::optional<at::Tensor>& perm_in) {
  check_feature_tensor(x_in, "x", 2, 2);
  check_linear_params(x_in, weight_in);
  check_feature_tensor(bias_in, "bias", 1, 1);
  check_same_dtype(x_in, "x", bias_in, "bias");
  check_same_device(x_in, "x", bias_in, "bias");
  TORCH_CHECK_VALUE(bias_in.size(0) == weight_in.size(0), "bias must have shape (Cmid,) with ",
                    "Cmid == weight.size(0) (", weight_in.size(0), "), got ", bias_in.sizes());
  check_segments(x_in, ptr_in, perm_in);

  const at::Tensor x = x_in.contiguous();
  const at::Tensor ptr = ptr_in.contiguous();
  c10::optional<at::Tensor> perm;
  if (perm_in.has_value()) perm = perm_in->contiguous();

  const int64_t E = x.size(0);
  const int64_t Cin = x.size(1);
  const int64_t Cmid = weight_in.size(0);
  const int64_t S = ptr.numel() - 1;
  at::Tensor out = at::empty({S, Cmid}, x.options());
  at::Tensor arg = at::empty({S, Cmid}, x.options().dtype(at::kLong));

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(),
                                  "linear_segment_max_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto acc_dtype = c10::CppTypeToScalarType<acc_t>::value;
    // (Cin, Cmid) copy of weight and a bias copy, both in acc_t: small, made once.
    const at::Tensor wT = weight_in.to(acc_dtype).t().contiguous();
    const at::Tensor bias = bias_in.to(acc_dtype).contiguous();
    const acc_t* wd = wT.data_ptr<acc_t>();
    const acc_t* bd = bias.data_ptr<acc_t>();
    const scalar_t* xd = x.data_ptr<scalar_t>();
    scalar_t* od = out.data_ptr<scalar_t>();
    int64_t* ad = arg.data_ptr<int64_t>();
#ifdef ESWN_LSM_AVX2
    // The AVX2 kernel tracks positions as int32: segments of 2^31 rows or more (E >= 2^31) take
    // the generic path.
    if (std::is_same<scalar_t, float>::value && use_avx2_fma() && E <= INT32_MAX) {
      const int64_t CmP = divup(Cmid, 8) * 8;
      at::Tensor wpad = at::zeros({Cin, CmP}, x.options().dtype(at::kFloat));
      wpad.narrow(1, 0, Cmid).copy_(weight_in.t());
      at::Tensor bpad = at::zeros({CmP}, x.options().dtype(at::kFloat));
      bpad.narrow(0, 0, Cmid).copy_(bias_in);
      const float* wp = wpad.data_ptr<float>();
      const float* bp = bpad.data_ptr<float>();
      const float* xf = reinterpret_cast<const float*>(xd);
      float* of = reinterpret_cast<float*>(od);
      with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
        at::parallel_for(0, S, segment_grain(E, S, Cin * Cmid + Cmid), [&](int64_t s0, int64_t s1) {
          linear_max_f32_avx2(seg, rows, xf, wp, bp, of, ad, Cin, Cmid, CmP, E, s0, s1);
        });
      });
      return;
    }
#endif
    with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
      at::parallel_for(0, S, segment_grain(E, S, Cin * Cmid + Cmid), [&](int64_t s0, int64_t s1) {
        // Common widths get a compile-time Cmid: the row's outputs then live in registers
        // across the k loop instead of being reloaded and stored for every k.
        switch (Cmid) {
          case 8: linear_max_segments<8>(seg, rows, xd, wd, bd, od, ad, Cin, Cmid, s0, s1); break;
          case 16: linear_max_segments<16>(seg, rows, xd, wd, bd, od, ad, Cin, Cmid, s0, s1); break;
          case 32: linear_max_segments<32>(seg, rows, xd, wd, bd, od, ad, Cin, Cmid, s0, s1); break;
          default: linear_max_segments<0>(seg, rows, xd, wd, bd, od, ad, Cin, Cmid, s0, s1);
        }
      });
    });
  });
  return std::make_tuple(out, arg);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> linear_segment_max_backward_cpu(
    const at::Tensor& grad_out_in, const at::Tensor& arg_in, const at::Tensor& x_in,
    const at::Tensor& weight_in) {
  check_feature_tensor(grad_out_in, "grad_out", 2, 2);
  check_arg_tensor(grad_out_in, arg_in);
  check_feature_tensor(x_in, "x", 2, 2);
  check_same_dtype(x_in, "x", grad_out_in, "grad_out");
  check_same_device(x_in, "x", grad_out_in, "grad_out");
  check_linear_params(x_in, weight_in);
  TORCH_CHECK_VALUE(grad_out_in.size(1) == weight_in.size(0), "grad_out must have shape (S, Cmid)",
                    " with Cmid == weight.size(0) (", weight_in.size(0), "), got ",
                    grad_out_in.sizes());

  const at::Tensor grad_out = grad_out_in.contiguous();
  const at::Tensor arg = arg_in.contiguous();
  const at::Tensor x = x_in.contiguous();
  const int64_t E = x.size(0);
  const int64_t Cin = x.size(1);
  const int64_t Cmid = weight_in.size(0);
  const int64_t S = grad_out.size(0);

  at::Tensor grad_x = at::zeros({E, Cin}, x.options());
  at::Tensor grad_weight = at::empty({Cmid, Cin}, x.options());
  at::Tensor grad_bias = at::empty({Cmid}, x.options());

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(),
                                  "linear_segment_max_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    constexpr bool same = std::is_same<acc_t, scalar_t>::value;
    const auto acc_dtype = c10::CppTypeToScalarType<acc_t>::value;
    const at::Tensor w = weight_in.to(acc_dtype).contiguous();  // (Cmid, Cin)
    // Half/bfloat16: accumulate grad_x in fp32, round once at the end.
    at::Tensor gx_acc = same ? grad_x : at::zeros({E, Cin}, x.options().dtype(acc_dtype));

    // Fixed chunking of the segments (shape-dependent only): at least 256 segments a chunk, at
    // most 64 chunks, and partials of at most ~4M accumulators in all.
    const int64_t width = Cmid * (Cin + 1);  // grad_weight row-major, then grad_bias
    int64_t nchunks = 0, chunk = 1;
    if (S > 0) {
      const int64_t cap = std::max<int64_t>(
          1, std::min<int64_t>(64, (int64_t(1) << 22) / std::max<int64_t>(1, width)));
      nchunks = std::min<int64_t>(divup(S, 256), cap);
      chunk = divup(S, nchunks);
      nchunks = divup(S, chunk);
    }
    std::vector<acc_t> partial(static_cast<size_t>(nchunks * width), acc_t(0));

    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    const int64_t* ad = arg.data_ptr<int64_t>();
    const scalar_t* xd = x.data_ptr<scalar_t>();
    const acc_t* wd = w.data_ptr<acc_t>();
    acc_t* gxd = gx_acc.data_ptr<acc_t>();

    at::parallel_for(0, nchunks, 1, [&](int64_t c0, int64_t c1) {
      for (int64_t ch = c0; ch < c1; ++ch) {
        acc_t* gw = partial.data() + ch * width;
        acc_t* gb = gw + Cmid * Cin;
        const int64_t s_end = std::min(S, (ch + 1) * chunk);
        for (int64_t s = ch * chunk; s < s_end; ++s) {
          for (int64_t c = 0; c < Cmid; ++c) {
            const int64_t e = ad[s * Cmid + c];
            check_arg_entry(e, s, c, E);
            if (e < 0) continue;
            const acc_t gv = static_cast<acc_t>(g[s * Cmid + c]);
            acc_t* __restrict gxr = gxd + e * Cin;
            const acc_t* __restrict wr = wd + c * Cin;
            const scalar_t* __restrict xr = xd + e * Cin;
            acc_t* __restrict gwr = gw + c * Cin;
            for (int64_t k = 0; k < Cin; ++k) gxr[k] += gv * wr[k];
            for (int64_t k = 0; k < Cin; ++k) gwr[k] += gv * static_cast<acc_t>(xr[k]);
            gb[c] += gv;
          }
        }
      }
    });

    // Sum the partials in chunk order.
    scalar_t* gwd = grad_weight.data_ptr<scalar_t>();
    scalar_t* gbd = grad_bias.data_ptr<scalar_t>();
    at::parallel_for(0, width, std::max<int64_t>(1, 16384 / std::max<int64_t>(1, nchunks)),
                     [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        acc_t t = acc_t(0);
        for (int64_t ch = 0; ch < nchunks; ++ch) t += partial[ch * width + i];
        if (i < Cmid * Cin) {
          gwd[i] = static_cast<scalar_t>(t);
        } else {
          gbd[i - Cmid * Cin] = static_cast<scalar_t>(t);
        }
      }
    });
    if (!same) grad_x.copy_(gx_acc);
  });
  return std::make_tuple(grad_x, grad_weight, grad_bias);
}

}  // namespace cpu
}  // namespace eswn_ops

TORCH_LIBRARY_IMPL(eswn_ops, CPU, m) {
  m.impl("linear_segment_max", &eswn_ops::cpu::linear_segment_max_cpu);
  m.impl("linear_segment_max_backward", &eswn_ops::cpu::linear_segment_max_backward_cpu);
}
