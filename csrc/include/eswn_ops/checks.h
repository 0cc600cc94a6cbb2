// Input checks shared by every backend. The Python wrappers (eswn_ops/_validate.py) already give
// the user friendly messages; these checks make a direct torch.ops.eswn_ops.* call just as safe
// (no crash, no out-of-bounds access). They are cheap: shapes, dtypes and devices only. Checks on
// values (ptr monotone, perm in range) are done by the CPU kernels while they run, and guarded
// (never trusted for addressing) by the CUDA kernels.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

namespace eswn_ops {

inline bool is_index_dtype(at::ScalarType t) {
  return t == at::kInt || t == at::kLong;
}

inline bool is_feature_dtype(at::ScalarType t) {
  return t == at::kFloat || t == at::kDouble || t == at::kHalf || t == at::kBFloat16;
}

inline void check_index_tensor(const at::Tensor& t, const char* name) {
  TORCH_CHECK_TYPE(is_index_dtype(t.scalar_type()), name, " must be int32 or int64, got ",
                   t.scalar_type());
  TORCH_CHECK_VALUE(t.dim() == 1, name, " must be 1-D, got ", t.dim(), " dims");
}

inline void check_feature_tensor(const at::Tensor& t, const char* name, int64_t min_dim,
                                 int64_t max_dim) {
  TORCH_CHECK_TYPE(is_feature_dtype(t.scalar_type()), name,
                   " must be a floating point tensor, got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.dim() >= min_dim && t.dim() <= max_dim, name, " must have ", min_dim,
                    (min_dim == max_dim ? "" : " or more"), " dims, got ", t.dim());
}

inline void check_same_device(const at::Tensor& a, const char* na, const at::Tensor& b,
                              const char* nb) {
  TORCH_CHECK_VALUE(a.device() == b.device(), nb, " is on ", b.device(), " but ", na, " is on ",
                    a.device());
}

// Segment layout shared by segment_max, linear_segment_max, segment_mean_gather and
// segment_softmax: ptr has S+1 entries; perm (optional) has one entry per row.
inline void check_segments(const at::Tensor& x, const at::Tensor& ptr,
                           const c10::optional<at::Tensor>& perm) {
  check_index_tensor(ptr, "ptr");
  TORCH_CHECK_VALUE(ptr.numel() >= 1, "ptr must have at least one entry (S+1 offsets)");
  check_same_device(x, "x", ptr, "ptr");
  if (perm.has_value()) {
    check_index_tensor(*perm, "perm");
    check_same_device(x, "x", *perm, "perm");
    TORCH_CHECK_VALUE(perm->numel() == x.size(0), "perm must have one entry per row of x (",
                      x.size(0), "), got ", perm->numel());
  }
}

inline void check_same_dtype(const at::Tensor& a, const char* na, const at::Tensor& b,
                             const char* nb) {
  TORCH_CHECK_TYPE(a.scalar_type() == b.scalar_type(), nb, " must have the same dtype as ", na,
                   " (", a.scalar_type(), "), got ", b.scalar_type());
}

// arg of segment_max_backward / linear_segment_max_backward: int64, same (S, C) shape as
// grad_out, same device. Its values are checked by the kernels.
inline void check_arg_tensor(const at::Tensor& grad_out, const at::Tensor& arg) {
  TORCH_CHECK_TYPE(arg.scalar_type() == at::kLong, "arg must be int64, got ", arg.scalar_type());
  TORCH_CHECK_VALUE(arg.sizes() == grad_out.sizes(), "arg must have the shape of grad_out (",
                    grad_out.sizes(), "), got ", arg.sizes());
  check_same_device(grad_out, "grad_out", arg, "arg");
}

}  // namespace eswn_ops
