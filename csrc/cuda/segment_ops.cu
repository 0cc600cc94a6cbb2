// CUDA implementations of the segment ops: segment_max(+backward), linear_segment_max
// (+backward), segment_mean_gather, segment_softmax(+backward). Kernels live in the per-op
// headers; this file holds the host wrappers and the registration. No host synchronisation.
//
// Forward variants of segment_max, linear_segment_max and segment_softmax: v1 (the kernels of
// segment_max.cuh / linear_segment_max.cuh / segment_softmax.cuh) and v2 (segment_v2.cuh, launched
// from segment_v2.cu, its own translation unit so that the two compile in parallel; float32 /
// float64 and moderate channel counts, v1 elsewhere, see segment_v2.cuh). The environment variable
// ESWN_SEG_VARIANT (read once, at the first call) is "auto" (the default), "v1" or "v2"; any other
// value raises a ValueError at every call of these ops. "auto" takes per op the variant that was
// faster on the H100 (2026-12-21, benchmarks/RESULTS.md; both variants bit-identical there):
// linear_segment_max v2 (1.5x at E = 262,144 and 5x at 4,194,304, C = 16, src-grouped; the
// perm-grouped case was not timed on v2: v1 is 1.2-1.4x slower there than on src-grouped rows,
// and v2's gather cost at 262,144 in segment_max, +0.014 ms, leaves it ahead), segment_max v2 on
// src-grouped segments (1.0x / 1.2x) and on perm-grouped ones from 2^24 elements on (v1 was 1.4x
// faster at 262,144 x 16, v2 1.26x faster at 4,194,304 x 16; the switch point between them is
// interpolated, not measured), segment_softmax v1 (1.1x-1.7x faster at both sizes). Backward
// kernels and segment_mean_gather have one variant. For tests, ESWN_SEG_V2_ROWS_PER_WARP sets the
// positions per warp of v2 (its results do not depend on it).
#include <torch/library.h>

#include <algorithm>
#include <cstdlib>
#include <string>

#include "eswn_ops/checks.h"

#include "linear_segment_max.cuh"
#include "segment_max.cuh"
#include "segment_mean_gather.cuh"
#include "segment_softmax.cuh"
#include "segment_v2_launch.h"

namespace eswn_ops {
namespace cuda {
namespace {

int64_t inner_size(const at::Tensor& t) {
  int64_t c = 1;
  for (int64_t d = 1; d < t.dim(); ++d) c *= t.size(d);
  return c;
}

std::vector<int64_t> with_rows(const at::Tensor& t, int64_t rows) {
  std::vector<int64_t> shape(t.sizes().begin(), t.sizes().end());
  shape[0] = rows;
  return shape;
}

struct SegInputs {
  at::Tensor x, ptr, perm;
  bool has_perm = false;
  int64_t E = 0, S = 0, C = 0;
  const at::Tensor* perm_p() const { return has_perm ? &perm : nullptr; }
};

SegInputs prepare_segments(const at::Tensor& x, const at::Tensor& ptr,
                           const c10::optional<at::Tensor>& perm, const char* xname) {
  check_feature_tensor(x, xname, 1, 64);
  check_cuda_tensor(x, xname);
  check_segments(x, ptr, perm);
  SegInputs in;
  in.x = x.contiguous();
  in.ptr = ptr.contiguous();
  in.has_perm = perm.has_value();
  if (in.has_perm) in.perm = perm->contiguous();
  in.E = x.size(0);
  in.S = ptr.numel() - 1;
  in.C = inner_size(x);
  return in;
}

// ------------------------------------------------------------------ variant selection (v1 / v2)
enum class SegVariant { kAuto, kV1, kV2 };

SegVariant seg_variant() {
  static const std::string raw = [] {
    const char* e = std::getenv("ESWN_SEG_VARIANT");
    return std::string(e != nullptr ? e : "");
  }();
  if (raw.empty() || raw == "auto") return SegVariant::kAuto;
  if (raw == "v1") return SegVariant::kV1;
  if (raw == "v2") return SegVariant::kV2;
  TORCH_CHECK_VALUE(false, "ESWN_SEG_VARIANT must be \"auto\" (the default), \"v1\" or ",
                    "\"v2\", got \"", raw, "\"");
  return SegVariant::kV1;
}

// Whether an op runs v2: forced by ESWN_SEG_VARIANT, else the measured choice ("auto" above).
bool use_v2(bool auto_choice) {
  const SegVariant v = seg_variant();
  return v == SegVariant::kV2 || (v == SegVariant::kAuto && auto_choice);
}

constexpr int64_t kV2PermMinElements = int64_t{1} << 24;  // segment_max (perm): v2 from here on

// v2_dtype, v2_rows_ok, linear_v2_ok and the v2 launchers: segment_v2_launch.h

// ------------------------------------------------------------------ segment_max
std::tuple<at::Tensor, at::Tensor> segment_max_cuda(const at::Tensor& x_in,
                                                    const at::Tensor& ptr_in,
                                                    const c10::optional<at::Tensor>& perm_in) {
  c10::cuda::CUDAGuard guard(x_in.device());
  SegInputs in = prepare_segments(x_in, ptr_in, perm_in, "x");
  auto out = at::empty(with_rows(in.x, in.S), in.x.options());
  auto arg = at::empty(with_rows(in.x, in.S), in.x.options().dtype(at::kLong));
  if (in.S == 0 || in.C == 0) return {out, arg};
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const unsigned grid = grid_for(in.S, kSegWarpsPerBlock);
  const bool want_v2 = use_v2(!in.has_perm || in.E * in.C >= kV2PermMinElements);
  ESWN_DISPATCH_FEATURES(in.x.scalar_type(), "segment_max_cuda", [&] {
    dispatch_ptr_perm(in.ptr, in.perm_p(), [&](auto ptag, auto qtag) {
      using ptr_t = decltype(ptag);
      using perm_t = decltype(qtag);
      constexpr int VM = max_vec<scalar_t>();
      const scalar_t* xp = in.E > 0 ? in.x.data_ptr<scalar_t>() : nullptr;
      if constexpr (v2_dtype<scalar_t>()) {
        if (want_v2 && v2_rows_ok(in.E, in.C, sizeof(scalar_t))) {
          segment_max_v2_launch<scalar_t, ptr_t, perm_t>(
              xp, in.ptr.data_ptr<ptr_t>(), perm_ptr<perm_t>(in.perm_p()),
              out.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(), in.S, in.E, in.C, stream);
          return;
        }
      }
      if (use_vec<scalar_t>(in.C, {xp, out.data_ptr()})) {
        segment_max_kernel<scalar_t, ptr_t, perm_t, VM>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(
            xp, in.ptr.data_ptr<ptr_t>(), perm_ptr<perm_t>(in.perm_p()),
            out.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(), in.S, in.E, in.C,
            lanes_for(in.C / VM));
      } else {
        segment_max_kernel<scalar_t, ptr_t, perm_t, 1><<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(
            xp, in.ptr.data_ptr<ptr_t>(), perm_ptr<perm_t>(in.perm_p()),
            out.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(), in.S, in.E, in.C,
            lanes_for(in.C));
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {out, arg};
}

at::Tensor segment_max_backward_cuda(const at::Tensor& grad_out_in, const at::Tensor& arg_in,
                                     int64_t num_rows) {
  check_feature_tensor(grad_out_in, "grad_out", 1, 64);
  check_cuda_tensor(grad_out_in, "grad_out");
  TORCH_CHECK_TYPE(arg_in.scalar_type() == at::kLong, "arg must be int64, got ",
                   arg_in.scalar_type());
  check_same_device(grad_out_in, "grad_out", arg_in, "arg");
  TORCH_CHECK_VALUE(arg_in.sizes() == grad_out_in.sizes(), "arg must have the shape of grad_out ",
                    grad_out_in.sizes(), ", got ", arg_in.sizes());
  TORCH_CHECK_VALUE(num_rows >= 0, "num_rows must be >= 0, got ", num_rows);
  c10::cuda::CUDAGuard guard(grad_out_in.device());
  auto g = grad_out_in.contiguous();
  auto arg = arg_in.contiguous();
  auto grad_x = at::zeros(with_rows(g, num_rows), g.options());
  const int64_t C = inner_size(g);
  const int64_t total = g.numel();
  if (total == 0 || num_rows == 0 || C == 0) return grad_x;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  ESWN_DISPATCH_FEATURES(g.scalar_type(), "segment_max_backward_cuda", [&] {
    segment_max_backward_kernel<scalar_t><<<grid_for(total, 256), 256, 0, stream>>>(
        g.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(), grad_x.data_ptr<scalar_t>(), total, C,
        num_rows);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return grad_x;
}

// ------------------------------------------------------------------ linear_segment_max
std::tuple<at::Tensor, at::Tensor> linear_segment_max_cuda(
    const at::Tensor& x_in, const at::Tensor& weight_in, const at::Tensor& bias_in,
    const at::Tensor& ptr_in, const c10::optional<at::Tensor>& perm_in) {
  c10::cuda::CUDAGuard guard(x_in.device());
  check_feature_tensor(x_in, "x", 2, 2);
  check_feature_tensor(weight_in, "weight", 2, 2);
  check_feature_tensor(bias_in, "bias", 1, 1);
  check_same_device(x_in, "x", weight_in, "weight");
  check_same_device(x_in, "x", bias_in, "bias");
  TORCH_CHECK_TYPE(weight_in.scalar_type() == x_in.scalar_type() &&
                       bias_in.scalar_type() == x_in.scalar_type(),
                   "x, weight and bias must have the same dtype, got ", x_in.scalar_type(), ", ",
                   weight_in.scalar_type(), ", ", bias_in.scalar_type());
  TORCH_CHECK_VALUE(weight_in.size(1) == x_in.size(1), "weight must be (Cmid, Cin) with Cin = ",
                    x_in.size(1), ", got ", weight_in.sizes());
  TORCH_CHECK_VALUE(bias_in.size(0) == weight_in.size(0), "bias must have Cmid = ",
                    weight_in.size(0), " entries, got ", bias_in.size(0));
  SegInputs in = prepare_segments(x_in, ptr_in, perm_in, "x");
  const int64_t Cin = x_in.size(1);
  const int64_t Cmid = weight_in.size(0);
  TORCH_CHECK_VALUE(Cin < (int64_t{1} << 30) && Cmid < (int64_t{1} << 30),
                    "linear_segment_max: channel counts too large");
  auto weight = weight_in.contiguous();
  auto bias = bias_in.contiguous();
  auto out = at::empty({in.S, Cmid}, in.x.options());
  auto arg = at::empty({in.S, Cmid}, in.x.options().dtype(at::kLong));
  if (in.S == 0 || Cmid == 0) return {out, arg};
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t CmidP = ceil_div(Cmid, kLinCh) * kLinCh;
  const size_t optin = at::cuda::getCurrentDeviceProperties()->sharedMemPerBlockOptin;
  const bool want_v2 = use_v2(true);
  ESWN_DISPATCH_FEATURES(in.x.scalar_type(), "linear_segment_max_cuda", [&] {
    using acc = acc_t<scalar_t>;
    int64_t wpb = 8;
    while (wpb > 1 && linear_smem_bytes(Cin, CmidP, wpb, sizeof(acc)) > optin) wpb >>= 1;
    const size_t smem = linear_smem_bytes(Cin, CmidP, wpb, sizeof(acc));
    TORCH_CHECK(smem <= optin, "linear_segment_max (CUDA): weight of ", Cmid, " x ", Cin,
                " does not fit in shared memory (", smem, " > ", optin, " bytes)");
    dispatch_ptr_perm(in.ptr, in.perm_p(), [&](auto ptag, auto qtag) {
      using ptr_t = decltype(ptag);
      using perm_t = decltype(qtag);
      if constexpr (v2_dtype<scalar_t>()) {
        if (want_v2 && linear_v2_ok<scalar_t>(in.E, Cin, Cmid)) {
          linear_segment_max_v2_launch<scalar_t, ptr_t, perm_t>(
              in.x.data_ptr<scalar_t>(), weight.data_ptr<scalar_t>(), bias.data_ptr<scalar_t>(),
              in.ptr.data_ptr<ptr_t>(), perm_ptr<perm_t>(in.perm_p()), out.data_ptr<scalar_t>(),
              arg.data_ptr<int64_t>(), in.S, in.E, Cin, Cmid, stream);
          return;
        }
      }
      auto kfn = linear_segment_max_kernel<scalar_t, ptr_t, perm_t>;
      allow_dynamic_smem(kfn, smem);
      kfn<<<grid_for(in.S, wpb), static_cast<unsigned>(wpb * 32), smem, stream>>>(
          in.E > 0 ? in.x.data_ptr<scalar_t>() : nullptr, weight.data_ptr<scalar_t>(),
          bias.data_ptr<scalar_t>(), in.ptr.data_ptr<ptr_t>(), perm_ptr<perm_t>(in.perm_p()),
          out.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(), in.S, in.E, static_cast<int>(Cin),
          static_cast<int>(Cmid));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {out, arg};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> linear_segment_max_backward_cuda(
    const at::Tensor& grad_out_in, const at::Tensor& arg_in, const at::Tensor& x_in,
    const at::Tensor& weight_in) {
  c10::cuda::CUDAGuard guard(x_in.device());
  check_feature_tensor(grad_out_in, "grad_out", 2, 2);
  check_feature_tensor(x_in, "x", 2, 2);
  check_feature_tensor(weight_in, "weight", 2, 2);
  check_cuda_tensor(x_in, "x");
  check_same_device(x_in, "x", grad_out_in, "grad_out");
  check_same_device(x_in, "x", arg_in, "arg");
  check_same_device(x_in, "x", weight_in, "weight");
  TORCH_CHECK_TYPE(arg_in.scalar_type() == at::kLong, "arg must be int64, got ",
                   arg_in.scalar_type());
  TORCH_CHECK_TYPE(grad_out_in.scalar_type() == x_in.scalar_type() &&
                       weight_in.scalar_type() == x_in.scalar_type(),
                   "grad_out, x and weight must have the same dtype");
  TORCH_CHECK_VALUE(arg_in.sizes() == grad_out_in.sizes(), "arg must have the shape of grad_out ",
                    grad_out_in.sizes(), ", got ", arg_in.sizes());
  TORCH_CHECK_VALUE(weight_in.size(1) == x_in.size(1) && weight_in.size(0) == grad_out_in.size(1),
                    "weight must be (Cmid, Cin) = (", grad_out_in.size(1), ", ", x_in.size(1),
                    "), got ", weight_in.sizes());
  const int64_t S = grad_out_in.size(0);
  const int64_t Cmid = weight_in.size(0);
  const int64_t Cin = weight_in.size(1);
  const int64_t E = x_in.size(0);
  TORCH_CHECK_VALUE(Cin < (int64_t{1} << 30) && Cmid < (int64_t{1} << 30),
                    "linear_segment_max_backward: channel counts too large");
  auto g = grad_out_in.contiguous();
  auto arg = arg_in.contiguous();
  auto x = x_in.contiguous();
  auto weight = weight_in.contiguous();
  auto grad_x = at::zeros({E, Cin}, x.options());
  auto grad_weight = at::empty({Cmid, Cin}, x.options());
  auto grad_bias = at::empty({Cmid}, x.options());
  if (S == 0 || Cmid == 0) {
    grad_weight.zero_();
    grad_bias.zero_();
    return {grad_x, grad_weight, grad_bias};
  }
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  ESWN_DISPATCH_FEATURES(x.scalar_type(), "linear_segment_max_backward_cuda", [&] {
    using acc = acc_t<scalar_t>;
    if (E > 0 && Cin > 0) {
      linear_segment_max_backward_x_kernel<scalar_t><<<grid_for(S, 8), 256, 0, stream>>>(
          g.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(), weight.data_ptr<scalar_t>(),
          grad_x.data_ptr<scalar_t>(), S, E, static_cast<int>(Cin), static_cast<int>(Cmid));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    // Segments per stage-1 block: a function of S only (fixed summation order).
    const int64_t spb = std::max<int64_t>(32, ceil_div(S, 4096));
    const int64_t nb = ceil_div(S, spb);
    const int64_t P = Cmid * (Cin + 1);
    auto partial = at::empty({P * nb}, x.options().dtype(c10::CppTypeToScalarType<acc>::value));
    linear_segment_max_backward_w_partial_kernel<scalar_t>
        <<<static_cast<unsigned>(nb), 256, 0, stream>>>(
            g.data_ptr<scalar_t>(), arg.data_ptr<int64_t>(),
            E > 0 ? x.data_ptr<scalar_t>() : nullptr, partial.data_ptr<acc>(), S, E,
            static_cast<int>(Cin), static_cast<int>(Cmid), spb, nb);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    linear_segment_max_backward_w_final_kernel<scalar_t>
        <<<grid_for(P, 1), 256, 0, stream>>>(partial.data_ptr<acc>(),
                                             grad_weight.data_ptr<scalar_t>(),
                                             grad_bias.data_ptr<scalar_t>(),
                                             static_cast<int>(Cin), static_cast<int>(Cmid), nb);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_x, grad_weight, grad_bias};
}

// ------------------------------------------------------------------ segment_mean_gather
at::Tensor segment_mean_gather_cuda(const at::Tensor& x_in, const at::Tensor& ptr_in,
                                    const c10::optional<at::Tensor>& perm_in) {
  c10::cuda::CUDAGuard guard(x_in.device());
  SegInputs in = prepare_segments(x_in, ptr_in, perm_in, "x");
  if (in.S == 0 || in.E == 0 || in.C == 0) return at::zeros_like(in.x);
  auto out = at::empty_like(in.x);
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const unsigned grid = grid_for(in.S, kSegWarpsPerBlock);
  ESWN_DISPATCH_FEATURES(in.x.scalar_type(), "segment_mean_gather_cuda", [&] {
    dispatch_ptr_perm(in.ptr, in.perm_p(), [&](auto ptag, auto qtag) {
      using ptr_t = decltype(ptag);
      using perm_t = decltype(qtag);
      constexpr int VM = max_vec<scalar_t>();
      const scalar_t* xp = in.x.data_ptr<scalar_t>();
      const ptr_t* pp = in.ptr.data_ptr<ptr_t>();
      const perm_t* qp = perm_ptr<perm_t>(in.perm_p());
      scalar_t* op = out.data_ptr<scalar_t>();
      launch_zero_uncovered(op, pp, qp, in.S, in.E, in.C, stream);
      if (use_vec<scalar_t>(in.C, {xp, op})) {
        segment_mean_gather_kernel<scalar_t, ptr_t, perm_t, VM>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(xp, pp, qp, op, in.S, in.E, in.C,
                                                         lanes_for(in.C / VM));
      } else {
        segment_mean_gather_kernel<scalar_t, ptr_t, perm_t, 1>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(xp, pp, qp, op, in.S, in.E, in.C,
                                                         lanes_for(in.C));
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

// ------------------------------------------------------------------ segment_softmax
at::Tensor segment_softmax_cuda(const at::Tensor& x_in, const at::Tensor& ptr_in,
                                const c10::optional<at::Tensor>& perm_in, bool log) {
  c10::cuda::CUDAGuard guard(x_in.device());
  SegInputs in = prepare_segments(x_in, ptr_in, perm_in, "x");
  if (in.S == 0 || in.E == 0 || in.C == 0) return at::zeros_like(in.x);
  auto out = at::empty_like(in.x);
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const unsigned grid = grid_for(in.S, kSegWarpsPerBlock);
  const bool want_v2 = use_v2(false);
  ESWN_DISPATCH_FEATURES(in.x.scalar_type(), "segment_softmax_cuda", [&] {
    dispatch_ptr_perm(in.ptr, in.perm_p(), [&](auto ptag, auto qtag) {
      using ptr_t = decltype(ptag);
      using perm_t = decltype(qtag);
      constexpr int VM = max_vec<scalar_t>();
      const scalar_t* xp = in.x.data_ptr<scalar_t>();
      const ptr_t* pp = in.ptr.data_ptr<ptr_t>();
      const perm_t* qp = perm_ptr<perm_t>(in.perm_p());
      scalar_t* op = out.data_ptr<scalar_t>();
      launch_zero_uncovered(op, pp, qp, in.S, in.E, in.C, stream);
      if constexpr (v2_dtype<scalar_t>()) {
        if (want_v2 && v2_rows_ok(in.E, in.C, sizeof(scalar_t))) {
          segment_softmax_v2_launch<scalar_t, ptr_t, perm_t>(xp, pp, qp, op, in.S, in.E, in.C,
                                                              log, stream);
          return;
        }
      }
      if (use_vec<scalar_t>(in.C, {xp, op})) {
        segment_softmax_kernel<scalar_t, ptr_t, perm_t, VM>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(xp, pp, qp, op, in.S, in.E, in.C,
                                                         lanes_for(in.C / VM), log);
      } else {
        segment_softmax_kernel<scalar_t, ptr_t, perm_t, 1>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(xp, pp, qp, op, in.S, in.E, in.C,
                                                         lanes_for(in.C), log);
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

at::Tensor segment_softmax_backward_cuda(const at::Tensor& grad_in, const at::Tensor& out_in,
                                         const at::Tensor& ptr_in,
                                         const c10::optional<at::Tensor>& perm_in, bool log) {
  c10::cuda::CUDAGuard guard(out_in.device());
  check_feature_tensor(grad_in, "grad_out", 1, 64);
  check_same_device(out_in, "out", grad_in, "grad_out");
  TORCH_CHECK_TYPE(grad_in.scalar_type() == out_in.scalar_type(),
                   "grad_out and out must have the same dtype, got ", grad_in.scalar_type(),
                   " and ", out_in.scalar_type());
  TORCH_CHECK_VALUE(grad_in.sizes() == out_in.sizes(), "grad_out must have the shape of out ",
                    out_in.sizes(), ", got ", grad_in.sizes());
  SegInputs in = prepare_segments(out_in, ptr_in, perm_in, "out");
  auto g = grad_in.contiguous();
  if (in.S == 0 || in.E == 0 || in.C == 0) return at::zeros_like(in.x);
  auto grad_x = at::empty_like(in.x);
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const unsigned grid = grid_for(in.S, kSegWarpsPerBlock);
  ESWN_DISPATCH_FEATURES(in.x.scalar_type(), "segment_softmax_backward_cuda", [&] {
    dispatch_ptr_perm(in.ptr, in.perm_p(), [&](auto ptag, auto qtag) {
      using ptr_t = decltype(ptag);
      using perm_t = decltype(qtag);
      constexpr int VM = max_vec<scalar_t>();
      const scalar_t* gp = g.data_ptr<scalar_t>();
      const scalar_t* yp = in.x.data_ptr<scalar_t>();
      const ptr_t* pp = in.ptr.data_ptr<ptr_t>();
      const perm_t* qp = perm_ptr<perm_t>(in.perm_p());
      scalar_t* op = grad_x.data_ptr<scalar_t>();
      launch_zero_uncovered(op, pp, qp, in.S, in.E, in.C, stream);
      if (use_vec<scalar_t>(in.C, {gp, yp, op})) {
        segment_softmax_backward_kernel<scalar_t, ptr_t, perm_t, VM>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(gp, yp, pp, qp, op, in.S, in.E, in.C,
                                                         lanes_for(in.C / VM), log);
      } else {
        segment_softmax_backward_kernel<scalar_t, ptr_t, perm_t, 1>
            <<<grid, kSegWarpsPerBlock * 32, 0, stream>>>(gp, yp, pp, qp, op, in.S, in.E, in.C,
                                                         lanes_for(in.C), log);
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return grad_x;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(eswn_ops, CUDA, m) {
  m.impl("segment_max", &cuda::segment_max_cuda);
  m.impl("segment_max_backward", &cuda::segment_max_backward_cuda);
  m.impl("linear_segment_max", &cuda::linear_segment_max_cuda);
  m.impl("linear_segment_max_backward", &cuda::linear_segment_max_backward_cuda);
  m.impl("segment_mean_gather", &cuda::segment_mean_gather_cuda);
  m.impl("segment_softmax", &cuda::segment_softmax_cuda);
  m.impl("segment_softmax_backward", &cuda::segment_softmax_backward_cuda);
}

}  // namespace eswn_ops
