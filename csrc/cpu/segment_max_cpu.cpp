// CPU kernels of segment_max and segment_max_backward (docs/kernel_contract.md).
//
// Forward: one task per block of segments; each segment is reduced by MaxReducer in segment
// order (first row wins ties, first NaN wins), so out/arg do not depend on the thread count.
// Backward: grad_x starts at zero and receives grad_out[s,c] at row arg[s,c]. Parallel over
// segments: for a valid arg (from the forward pass) every row belongs to at most one segment
// (perm is a permutation, validated in Python), so different segments write different rows.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "cpu/reducer.h"
#include "eswn_ops/checks.h"

namespace eswn_ops {
namespace cpu {

std::tuple<at::Tensor, at::Tensor> segment_max_cpu(const at::Tensor& x_in,
                                                   const at::Tensor& ptr_in,
                                                   const c10::optional<at::Tensor>& perm_in) {
  check_feature_tensor(x_in, "x", 2, 2);
  const SegmentInputs in = prepare_segments(x_in, ptr_in, perm_in);
  const at::Tensor& x = in.x;
  const at::Tensor& ptr = in.ptr;
  const c10::optional<at::Tensor>& perm = in.perm;
  const int64_t E = in.E, C = in.C, S = in.S;
  at::Tensor out = at::empty({S, C}, x.options());
  at::Tensor arg = at::empty({S, C}, x.options().dtype(at::kLong));

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "segment_max_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* xd = x.data_ptr<scalar_t>();
    scalar_t* od = out.data_ptr<scalar_t>();
    int64_t* ad = arg.data_ptr<int64_t>();
    with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
      at::parallel_for(0, S, segment_grain(E, S, C), [&](int64_t s0, int64_t s1) {
        std::vector<acc_t> best(static_cast<size_t>(C));
        std::vector<int32_t> pos(static_cast<size_t>(C));
        const auto row_values = [&](int64_t row) { return xd + row * C; };
        for (int64_t s = s0; s < s1; ++s) {
          int64_t b, e;
          seg.bounds(s, b, e);
          scalar_t* o = od + s * C;
          int64_t* a = ad + s * C;
          if (reduce_segment_argmax<acc_t>(b, e, rows, row_values, best.data(), pos.data(), a, C)) {
            for (int64_t c = 0; c < C; ++c) o[c] = static_cast<scalar_t>(best[c]);
          } else {
            for (int64_t c = 0; c < C; ++c) {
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

at::Tensor segment_max_backward_cpu(const at::Tensor& grad_out_in, const at::Tensor& arg_in,
                                    int64_t num_rows) {
  check_feature_tensor(grad_out_in, "grad_out", 2, 2);
  check_arg_tensor(grad_out_in, arg_in);
  TORCH_CHECK_VALUE(num_rows >= 0, "num_rows must be non-negative, got ", num_rows);
  const at::Tensor grad_out = grad_out_in.contiguous();
  const at::Tensor arg = arg_in.contiguous();
  const int64_t S = grad_out.size(0);
  const int64_t C = grad_out.size(1);
  at::Tensor grad_x = at::zeros({num_rows, C}, grad_out.options());

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(),
                                  "segment_max_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    const int64_t* ad = arg.data_ptr<int64_t>();
    scalar_t* gx = grad_x.data_ptr<scalar_t>();
    at::parallel_for(0, S, segment_grain(S, S, C), [&](int64_t s0, int64_t s1) {
      for (int64_t s = s0; s < s1; ++s) {
        const int64_t* a = ad + s * C;
        const scalar_t* gs = g + s * C;
        for (int64_t c = 0; c < C; ++c) {
          const int64_t r = a[c];
          check_arg_entry(r, s, c, num_rows);
          if (r >= 0) {
            scalar_t& dst = gx[r * C + c];
            dst = static_cast<scalar_t>(static_cast<acc_t>(dst) + static_cast<acc_t>(gs[c]));
          }
        }
      }
    });
  });
  return grad_x;
}

}  // namespace cpu
}  // namespace eswn_ops

TORCH_LIBRARY_IMPL(eswn_ops, CPU, m) {
  m.impl("segment_max", &eswn_ops::cpu::segment_max_cpu);
  m.impl("segment_max_backward", &eswn_ops::cpu::segment_max_backward_cpu);
}
