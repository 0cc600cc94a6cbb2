// C++ API of eswn_ops for LibTorch users.
//
// Every function calls the op registered under the `eswn_ops` namespace through the PyTorch
// dispatcher, so the CPU (and, in a CUDA build, CUDA) kernel is chosen from the inputs' device,
// exactly as torch.ops.eswn_ops.<name> does from Python. Semantics: docs/kernel_contract.md.
// Errors are thrown as c10::Error (c10::ValueError / c10::TypeError / c10::IndexError).
//
// These calls run the raw kernels: no autograd is attached (the Python package adds it). The
// *_backward functions are exposed so that C++ users can write their own autograd::Function.
//
// Link against the target eswn_ops::eswn_ops (find_package(eswn_ops)). Loading the library
// registers the ops; calling any function below guarantees that it is linked in.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <optional>
#include <tuple>

#if defined(_WIN32)
#if defined(ESWN_OPS_BUILDING_LIBRARY)
#define ESWN_OPS_API __declspec(dllexport)
#else
#define ESWN_OPS_API __declspec(dllimport)
#endif
#else
#define ESWN_OPS_API __attribute__((visibility("default")))
#endif

namespace eswn_ops {

// Edges (src, dst, dist) of all (n, m) of the same pair with ||xa[n] - xb[m]|| <= r, sorted by
// (src, dst). max_neighbors = k keeps each A-node's k nearest (ties: smaller dst); max_edges
// raises (c10::ValueError) when the count exceeds it. -1 = no limit.
ESWN_OPS_API std::tuple<at::Tensor, at::Tensor, at::Tensor> radius_edges(
    const at::Tensor& xa, const at::Tensor& xb, const at::Tensor& ptr_a, const at::Tensor& ptr_b,
    double r, int64_t max_neighbors = -1, int64_t max_edges = -1);

ESWN_OPS_API std::tuple<at::Tensor, at::Tensor> radius_edges_backward(
    const at::Tensor& grad_dist, const at::Tensor& xa, const at::Tensor& xb, const at::Tensor& src,
    const at::Tensor& dst, const at::Tensor& dist);

// (out (S,C), arg (S,C) int64): per-segment maximum and the first row attaining it.
ESWN_OPS_API std::tuple<at::Tensor, at::Tensor> segment_max(
    const at::Tensor& x, const at::Tensor& ptr,
    const std::optional<at::Tensor>& perm = std::nullopt);

ESWN_OPS_API at::Tensor segment_max_backward(const at::Tensor& grad_out, const at::Tensor& arg,
                                             int64_t num_rows);

// segment_max(x @ weight.T + bias, ptr, perm) without materialising the product.
ESWN_OPS_API std::tuple<at::Tensor, at::Tensor> linear_segment_max(
    const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& ptr,
    const std::optional<at::Tensor>& perm = std::nullopt);

// (grad_x, grad_weight, grad_bias)
ESWN_OPS_API std::tuple<at::Tensor, at::Tensor, at::Tensor> linear_segment_max_backward(
    const at::Tensor& grad_out, const at::Tensor& arg, const at::Tensor& x,
    const at::Tensor& weight);

// Every row receives the mean of its segment (rows in no segment: 0). Self-adjoint.
ESWN_OPS_API at::Tensor segment_mean_gather(const at::Tensor& x, const at::Tensor& ptr,
                                            const std::optional<at::Tensor>& perm = std::nullopt);

// Softmax (log = true: log-softmax) within each segment, per channel. x is (E,) or (E, C).
ESWN_OPS_API at::Tensor segment_softmax(const at::Tensor& x, const at::Tensor& ptr,
                                        const std::optional<at::Tensor>& perm = std::nullopt,
                                        bool log = false);

ESWN_OPS_API at::Tensor segment_softmax_backward(
    const at::Tensor& grad_out, const at::Tensor& out, const at::Tensor& ptr,
    const std::optional<at::Tensor>& perm = std::nullopt, bool log = false);

}  // namespace eswn_ops
