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
// Rows in no segment (only possible when perm is given and is not onto) get 0.
// The backward's exp(out) is computed by at::exp beforehand (vectorised); the forward's
// exp(x - max) needs the per-segment shift and uses std::exp in the kernel.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <vector>

#include "cpu/reducer.h"
#include "eswn_ops/checks.h"

namespace eswn_ops {
namespace cpu {

at::Tensor segment_softmax_cpu(const at::Tensor& x_in, const at::Tensor& ptr_in,
                               const c10::optional<at::Tensor>& perm_in, bool log) {
  check_feature_tensor(x_in, "x", 2, 2);
  check_segments(x_in, ptr_in, perm_in);
  const at::Tensor x = x_in.contiguous();
  const at::Tensor ptr = ptr_in.contiguous();
  c10::optional<at::Tensor> perm;
  if (perm_in.has_value()) perm = perm_in->contiguous();

  const int64_t E = x.size(0);
  const int64_t C = x.size(1);
  const int64_t S = ptr.numel() - 1;
  at::Tensor out = perm.has_value() ? at::zeros_like(x) : at::empty_like(x);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(),
                                  "segment_softmax_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    // exp(x - m) can be stored in out and reused only when out holds acc_t exactly.
    constexpr bool store_exp = std::is_same<acc_t, scalar_t>::value;
    const scalar_t* xd = x.data_ptr<scalar_t>();
    scalar_t* od = out.data_ptr<scalar_t>();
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
  check_segments(out_in, ptr_in, perm_in);
  const at::Tensor grad_out = grad_out_in.contiguous();
  const at::Tensor out = out_in.contiguous();
  const at::Tensor ptr = ptr_in.contiguous();
  c10::optional<at::Tensor> perm;
  if (perm_in.has_value()) perm = perm_in->contiguous();

  const int64_t E = out.size(0);
  const int64_t C = out.size(1);
  const int64_t S = ptr.numel() - 1;
  at::Tensor grad_x = perm.has_value() ? at::zeros_like(out) : at::empty_like(out);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, out.scalar_type(),
                                  "segment_softmax_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* gd = grad_out.data_ptr<scalar_t>();
    const scalar_t* yd = out.data_ptr<scalar_t>();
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
  return grad_x;
}

}  // namespace cpu
}  // namespace eswn_ops

TORCH_LIBRARY_IMPL(eswn_ops, CPU, m) {
  m.impl("segment_softmax", &eswn_ops::cpu::segment_softmax_cpu);
  m.impl("segment_softmax_backward", &eswn_ops::cpu::segment_softmax_backward_cpu);
}
