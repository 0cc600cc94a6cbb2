// CPU kernel of segment_mean_gather (docs/kernel_contract.md): out[perm[p]] = mean of x over the
// segment holding position p. It is its own adjoint, so there is no separate backward kernel
// (autograd calls this op on the incoming gradient).
//
// Per segment: SumReducer in segment order (acc_t), mean = sum / count, then a second walk over
// the same (cache-hot) rows writes the mean. Parallel over segments; with a valid perm each row is
// written by exactly one segment.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "cpu/reducer.h"
#include "eswn_ops/checks.h"

namespace eswn_ops {
namespace cpu {

at::Tensor segment_mean_gather_cpu(const at::Tensor& x_in, const at::Tensor& ptr_in,
                                   const c10::optional<at::Tensor>& perm_in) {
  check_feature_tensor(x_in, "x", 2, 2);
  const SegmentInputs in = prepare_segments(x_in, ptr_in, perm_in);
  const at::Tensor& x = in.x;
  const at::Tensor& ptr = in.ptr;
  const c10::optional<at::Tensor>& perm = in.perm;
  const int64_t E = in.E, C = in.C, S = in.S;
  // Without perm the segments tile all rows (ptr[0] == 0, ptr[S] == E), so every row is written.
  // With perm, a row missing from it ("in no segment") must read 0, hence zeros.
  at::Tensor out = perm.has_value() ? at::zeros_like(x) : at::empty_like(x);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(),
                                  "segment_mean_gather_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* xd = x.data_ptr<scalar_t>();
    scalar_t* od = out.data_ptr<scalar_t>();
    with_segments(ptr, perm, E, [&](const auto& seg, const auto& rows) {
      at::parallel_for(0, S, segment_grain(E, S, 2 * C), [&](int64_t s0, int64_t s1) {
        std::vector<acc_t> sumbuf(static_cast<size_t>(C));
        std::vector<scalar_t> meanbuf(static_cast<size_t>(C));
        acc_t* __restrict sum = sumbuf.data();
        scalar_t* __restrict mean = meanbuf.data();
        for (int64_t s = s0; s < s1; ++s) {
          int64_t b, e;
          seg.bounds(s, b, e);
          if (b == e) continue;
          SumReducer<acc_t>::init(sum, C);
          for (int64_t p = b; p < e; ++p) SumReducer<acc_t>::update(sum, xd + rows(p) * C, C);
          const acc_t n = static_cast<acc_t>(e - b);
          for (int64_t c = 0; c < C; ++c) mean[c] = static_cast<scalar_t>(sum[c] / n);
          for (int64_t p = b; p < e; ++p) {
            scalar_t* __restrict o = od + rows.unchecked(p) * C;
            for (int64_t c = 0; c < C; ++c) o[c] = mean[c];
          }
        }
      });
    });
  });
  return out;
}

}  // namespace cpu
}  // namespace eswn_ops

TORCH_LIBRARY_IMPL(eswn_ops, CPU, m) {
  m.impl("segment_mean_gather", &eswn_ops::cpu::segment_mean_gather_cpu);
}
