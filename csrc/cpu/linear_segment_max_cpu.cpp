// CPU kernels of linear_segment_max and linear_segment_max_backward (docs/kernel_contract.md).
//
// Forward: segment_max of y = x @ weight.T + bias without materialising y (E, Cmid). While a
// segment is walked, each row's Cmid outputs are computed into a per-thread buffer, in acc_t, as
// (sum_k x[e,k] * weight[c,k]) + bias[c] with k ascending, then fed to MaxReducer. The weight is
// transposed once to (Cin, Cmid) so the innermost loop runs over contiguous output channels
// (vectorised: y[:] += x[e,k] * wT[k,:]).
//
// float32 / float64 on a CPU with AVX2+FMA (picked at run time; the build itself targets the
// baseline ISA) take linear_max_avx2 instead: the weight is transposed and zero-padded to
// (Cin, CmP), CmP = Cmid rounded up to the lane count (8 float / 4 double), and output channels
// are handled 4 ymm at a time (32 float / 16 double), the positions kept in lanes of the same
// width as the values (int32 / int64) so one blend mask serves both. For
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
#include <type_traits>
#include <vector>


#include "cpu/reducer.h"
#include "cpu/x86_dispatch.h"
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


#ifdef ESWN_X86_SIMD
// One ymm of outputs: 8 float lanes (positions tracked as int32 lanes) or 4 double lanes
// (positions as int64 lanes), so positions and values blend with the same lane mask.
struct SimdF32 {
  using T = float;
  using V = __m256;
  using Pos = int32_t;
  static constexpr int L = 8;
  static ESWN_AVX2 V load(const T* p) { return _mm256_loadu_ps(p); }
  static ESWN_AVX2 V bcast(const T* p) { return _mm256_broadcast_ss(p); }
  static ESWN_AVX2 V fmadd(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
  static ESWN_AVX2 V zero() { return _mm256_setzero_ps(); }
  static ESWN_AVX2 V index(int64_t i) {
    return _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int32_t>(i)));
  }
  // MaxReducer's rule: take a iff a > best, or a is NaN and best is not.
  static ESWN_AVX2 void update(V& best, V& pos, V a, V idx) {
    const V take = _mm256_or_ps(_mm256_cmp_ps(a, best, _CMP_GT_OQ),
                                _mm256_and_ps(_mm256_cmp_ps(a, a, _CMP_UNORD_Q),
                                              _mm256_cmp_ps(best, best, _CMP_ORD_Q)));
    best = _mm256_blendv_ps(best, a, take);
    pos = _mm256_blendv_ps(pos, idx, take);
  }
  static ESWN_AVX2 void store(T* b, Pos* q, V best, V pos) {
    _mm256_storeu_ps(b, best);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(q), _mm256_castps_si256(pos));
  }
};

struct SimdF64 {
  using T = double;
  using V = __m256d;
  using Pos = int64_t;
  static constexpr int L = 4;
  static ESWN_AVX2 V load(const T* p) { return _mm256_loadu_pd(p); }
  static ESWN_AVX2 V bcast(const T* p) { return _mm256_broadcast_sd(p); }
  static ESWN_AVX2 V fmadd(V a, V b, V c) { return _mm256_fmadd_pd(a, b, c); }
  static ESWN_AVX2 V zero() { return _mm256_setzero_pd(); }
  static ESWN_AVX2 V index(int64_t i) { return _mm256_castsi256_pd(_mm256_set1_epi64x(i)); }
  static ESWN_AVX2 void update(V& best, V& pos, V a, V idx) {
    const V take = _mm256_or_pd(_mm256_cmp_pd(a, best, _CMP_GT_OQ),
                                _mm256_and_pd(_mm256_cmp_pd(a, a, _CMP_UNORD_Q),
                                              _mm256_cmp_pd(best, best, _CMP_ORD_Q)));
    best = _mm256_blendv_pd(best, a, take);
    pos = _mm256_blendv_pd(pos, idx, take);
  }
  static ESWN_AVX2 void store(T* b, Pos* q, V best, V pos) {
    _mm256_storeu_pd(b, best);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(q), _mm256_castpd_si256(pos));
  }
};

constexpr int kChunkVecs = 4;  // output channels per pass: 4 ymm (32 float / 16 double)

// y[j] (lanes of vector j of this channel chunk) = bias + sum_k x[k] * w[k, :], k ascending.
template <typename Sd, int NB>
ESWN_AVX2 void lin_row(const typename Sd::T* __restrict xr, const typename Sd::T* __restrict w,
                       const typename Sd::T* __restrict bias, int64_t Cin, int64_t CmP,
                       typename Sd::V* y) {
  for (int j = 0; j < NB; ++j) y[j] = Sd::load(bias + Sd::L * j);
  for (int64_t k = 0; k < Cin; ++k) {
    const typename Sd::V xk = Sd::bcast(xr + k);
    const typename Sd::T* __restrict wk = w + k * CmP;
    for (int j = 0; j < NB; ++j) y[j] = Sd::fmadd(xk, Sd::load(wk + Sd::L * j), y[j]);
  }
}

// Two rows at once (two independent FMA chains per vector), same arithmetic per row.
template <typename Sd, int NB>
ESWN_AVX2 void lin_row2(const typename Sd::T* __restrict x0, const typename Sd::T* __restrict x1,
                        const typename Sd::T* __restrict w, const typename Sd::T* __restrict bias,
                        int64_t Cin, int64_t CmP, typename Sd::V* y0, typename Sd::V* y1) {
  for (int j = 0; j < NB; ++j) y0[j] = y1[j] = Sd::load(bias + Sd::L * j);
  for (int64_t k = 0; k < Cin; ++k) {
    const typename Sd::V a = Sd::bcast(x0 + k);
    const typename Sd::V b = Sd::bcast(x1 + k);
    const typename Sd::T* __restrict wk = w + k * CmP;
    for (int j = 0; j < NB; ++j) {
      const typename Sd::V wv = Sd::load(wk + Sd::L * j);
      y0[j] = Sd::fmadd(a, wv, y0[j]);
      y1[j] = Sd::fmadd(b, wv, y1[j]);
    }
  }
}

// Prefetch the x row of position q (perm only; identity rows stream in order). The perm entry is
// not range-checked here: a prefetch never faults, and the address is formed as an integer.
template <typename T, typename Rows>
ESWN_AVX2 void prefetch_row(const Rows& rows, const T* xd, int64_t q, int64_t E, int64_t Cin) {
  if (!std::is_same<Rows, IdentityRows>::value && q < E) {
    const uintptr_t a = reinterpret_cast<uintptr_t>(xd) +
                        static_cast<uintptr_t>(rows.unchecked(q)) * static_cast<uintptr_t>(Cin) *
                            sizeof(T);
    __builtin_prefetch(reinterpret_cast<const void*>(a), 0, 3);
  }
}

// Max/argmax over positions [b, e) (non-empty, e - b <= INT32_MAX) of the NB vectors of one
// channel chunk; writes the chunk's best values and positions (relative to b) to bbuf / pbuf.
template <typename Sd, int NB, typename Rows>
ESWN_AVX2 void lin_max_chunk(const Rows& rows, int64_t b, int64_t e, const typename Sd::T* xd,
                             const typename Sd::T* w, const typename Sd::T* bias, int64_t Cin,
                             int64_t CmP, int64_t E, typename Sd::T* bbuf,
                             typename Sd::Pos* pbuf) {
  using V = typename Sd::V;
  constexpr int64_t kAhead = 12;
  V best[NB], pos[NB], y0[NB], y1[NB];
  for (int64_t q = b; q < std::min(e, b + kAhead); ++q) prefetch_row(rows, xd, q, E, Cin);
  lin_row<Sd, NB>(xd + rows(b) * Cin, w, bias, Cin, CmP, best);
  for (int j = 0; j < NB; ++j) pos[j] = Sd::zero();  // position 0 (all-zero bits)
  int64_t p = b + 1;
  for (; p + 1 < e; p += 2) {
    prefetch_row(rows, xd, p + kAhead, E, Cin);
    prefetch_row(rows, xd, p + kAhead + 1, E, Cin);
    const typename Sd::T* x0 = xd + rows(p) * Cin;
    const typename Sd::T* x1 = xd + rows(p + 1) * Cin;
    lin_row2<Sd, NB>(x0, x1, w, bias, Cin, CmP, y0, y1);
    const V i0 = Sd::index(p - b);
    const V i1 = Sd::index(p + 1 - b);
    for (int j = 0; j < NB; ++j) {
      Sd::update(best[j], pos[j], y0[j], i0);
      Sd::update(best[j], pos[j], y1[j], i1);
    }
  }
  if (p < e) {
    lin_row<Sd, NB>(xd + rows(p) * Cin, w, bias, Cin, CmP, y0);
    const V i0 = Sd::index(p - b);
    for (int j = 0; j < NB; ++j) Sd::update(best[j], pos[j], y0[j], i0);
  }
  for (int j = 0; j < NB; ++j) Sd::store(bbuf + Sd::L * j, pbuf + Sd::L * j, best[j], pos[j]);
}

// Segments [s0, s1). wp: weight transposed and zero-padded, (Cin, CmP), CmP = Cmid rounded up to
// Sd::L; bp: bias zero-padded to CmP.
template <typename Sd, typename Seg, typename Rows>
__attribute__((target("avx2,fma"))) void linear_max_avx2(
    const Seg& seg, const Rows& rows, const typename Sd::T* xd, const typename Sd::T* wp,
    const typename Sd::T* bp, typename Sd::T* od, int64_t* ad, int64_t Cin, int64_t Cmid,
    int64_t CmP, int64_t E, int64_t s0, int64_t s1) {
  using T = typename Sd::T;
  constexpr int64_t W = kChunkVecs * Sd::L;
  alignas(32) T bbuf[W];
  alignas(32) typename Sd::Pos pbuf[W];
  for (int64_t s = s0; s < s1; ++s) {
    int64_t b, e;
    seg.bounds(s, b, e);
    T* o = od + s * Cmid;
    int64_t* a = ad + s * Cmid;
    if (b == e) {
      for (int64_t c = 0; c < Cmid; ++c) {
        o[c] = T(0);
        a[c] = -1;
      }
      continue;
    }
    for (int64_t c0 = 0; c0 < CmP; c0 += W) {
      const T* w = wp + c0;
      const T* bias = bp + c0;
      switch (std::min<int64_t>(kChunkVecs, (CmP - c0) / Sd::L)) {
        case 1: lin_max_chunk<Sd, 1>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf); break;
        case 2: lin_max_chunk<Sd, 2>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf); break;
        case 3: lin_max_chunk<Sd, 3>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf); break;
        default: lin_max_chunk<Sd, 4>(rows, b, e, xd, w, bias, Cin, CmP, E, bbuf, pbuf);
      }
      const int64_t n = std::min<int64_t>(W, Cmid - c0);
      for (int64_t j = 0; j < n; ++j) {
        o[c0 + j] = bbuf[j];
        a[c0 + j] = rows.unchecked(b + static_cast<int64_t>(pbuf[j]));
      }
    }
  }
}
#undef ESWN_AVX2
#endif  // ESWN_X86_SIMD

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
  const SegmentInputs in = prepare_segments(x_in, ptr_in, perm_in);
  const at::Tensor& x = in.x;
  const at::Tensor& ptr = in.ptr;
  const c10::optional<at::Tensor>& perm = in.perm;
  const int64_t E = in.E, Cin = in.C, S = in.S;
  const int64_t Cmid = weight_in.size(0);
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
#ifdef ESWN_X86_SIMD
    // The AVX2 kernel tracks positions as int32: segments of 2^31 rows or more (E >= 2^31) take
    // the generic path.
    if ((std::is_same<scalar_t, float>::value || std::is_same<scalar_t, double>::value) &&
        use_avx2_fma() && E <= INT32_MAX) {
      using Sd = typename std::conditional<std::is_same<scalar_t, float>::value, SimdF32,
                                           SimdF64>::type;
      using T = typename Sd::T;
      const int64_t CmP = divup(Cmid, Sd::L) * Sd::L;
      at::Tensor wpad = at::zeros({Cin, CmP}, x.options());
      wpad.narrow(1, 0, Cmid).copy_(weight_in.t());
      at::Tensor bpad = at::zeros({CmP}, x.options());
      bpad.narrow(0, 0, Cmid).copy_(bias_in);
      const T* wp = reinterpret_cast<const T*>(wpad.data_ptr());
      const T* bp = reinterpret_cast<const T*>(bpad.data_ptr());
      const T* xt = reinterpret_cast<const T*>(xd);
      T* ot = reinterpret_cast<T*>(od);
      with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
        at::parallel_for(0, S, segment_grain(E, S, Cin * Cmid + Cmid), [&](int64_t s0, int64_t s1) {
          linear_max_avx2<Sd>(seg, rows, xt, wp, bp, ot, ad, Cin, Cmid, CmP, E, s0, s1);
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
