// The forward segment ops of the Triton backend with their host path in C++ (launch.h says
// why): the op bodies of eswn_ops/triton/{segment_max, linear_segment_max,
// segment_mean_gather, segment_softmax}.py for the common case, planning the same launch
// (tile choice eswn_ops/triton/_utils.seg_tile, int32/int64 offsets) and launching the kernel
// that Triton compiled for it.
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>
#include <string>
#include <vector>

namespace eswn_ops {
namespace triton_native {

// One CONFIG entry of a Triton segment op (eswn_ops/triton/<op>.py); the defaults are those
// that _utils.seg_tile and the op bodies use for a missing key.
struct SegConfig {
  int64_t budget = 4096;
  double row_factor = 1.0;
  int64_t min_r = 4;
  int64_t max_r = 64;
  int64_t max_segs = 16;
  int64_t num_warps = 4;
  int64_t max_c = 128;
  int64_t min_programs = 264;
  int64_t default_r = 32;
  int64_t block_k = 32;
  std::string dot = "ieee";
};
// name: "<op>/<grouping>", e.g. "segment_max/src", "segment_softmax/perm"
void set_config(const std::string& name, const SegConfig& cfg);

struct Result {
  enum Kind { kNotHandled = 0, kLaunched = 1, kMiss = 2 };
  Kind kind = kNotHandled;
  std::vector<at::Tensor> outputs;
  std::string check;  // on a miss: the planned launch (Launch::check)
};

// launch = false: plan only, for any device (the tests compare the plan with the Python
// path's launch on CPU tensors); nothing is allocated or launched, kind is kMiss.
Result segment_max(const at::Tensor& x, const at::Tensor& ptr,
                   const std::optional<at::Tensor>& perm, bool launch);
Result linear_segment_max(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                          const at::Tensor& ptr, const std::optional<at::Tensor>& perm,
                          bool launch);
Result segment_mean_gather(const at::Tensor& x, const at::Tensor& ptr,
                           const std::optional<at::Tensor>& perm, bool launch);
Result segment_softmax(const at::Tensor& x, const at::Tensor& ptr,
                       const std::optional<at::Tensor>& perm, bool log, bool launch);

}  // namespace triton_native
}  // namespace eswn_ops
