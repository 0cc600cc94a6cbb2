// CPU kernels of linear_segment_max and linear_segment_max_backward (docs/kernel_contract.md).
//
// Forward: segment_max of y = x @ weight.T + bias without materialising y (E, Cmid). While a
// segment is walked, each row's Cmid outputs are computed into a per-thread buffer, in acc_t, as
// (sum_k x[e,k] * weight[c,k]) + bias[c] with k ascending, then fed to MaxReducer. The weight is
// transposed once to (Cin, Cmid) so the innermost loop runs over contiguous output channels
// (vectorised: y[:] += x[e,k] * wT[k,:]).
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
#include <vector>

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
    with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
      at::parallel_for(0, S, segment_grain(E, S, Cin * Cmid + Cmid), [&](int64_t s0, int64_t s1) {
        std::vector<acc_t> ybuf(static_cast<size_t>(Cmid));
        std::vector<acc_t> best(static_cast<size_t>(Cmid));
        std::vector<int32_t> pos(static_cast<size_t>(Cmid));
        acc_t* __restrict y = ybuf.data();
        const auto row_values = [&](int64_t row) -> const acc_t* {
          const scalar_t* xr = xd + row * Cin;
          for (int64_t c = 0; c < Cmid; ++c) y[c] = acc_t(0);
          for (int64_t k = 0; k < Cin; ++k) {
            const acc_t xk = static_cast<acc_t>(xr[k]);
            const acc_t* __restrict wk = wd + k * Cmid;
            for (int64_t c = 0; c < Cmid; ++c) y[c] += xk * wk[c];
          }
          for (int64_t c = 0; c < Cmid; ++c) y[c] += bd[c];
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
