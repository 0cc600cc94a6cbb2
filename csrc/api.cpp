// The C++ API (csrc/include/eswn_ops/eswn_ops.h): thin wrappers that look the ops up in the
// dispatcher once and call them, so that the backend is chosen from the inputs' device.
#include "eswn_ops/eswn_ops.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <c10/core/SymInt.h>

namespace eswn_ops {
namespace {

template <typename Sig>
c10::TypedOperatorHandle<Sig> op(const char* name) {
  return c10::Dispatcher::singleton().findSchemaOrThrow(name, "").typed<Sig>();
}

using OptT = std::optional<at::Tensor>;
using T2 = std::tuple<at::Tensor, at::Tensor>;
using T3 = std::tuple<at::Tensor, at::Tensor, at::Tensor>;

// (E,) -> (E, 1) for the segment_softmax ops, as the Python wrapper does
at::Tensor as_2d(const at::Tensor& x) { return x.dim() == 1 ? x.unsqueeze(1) : x; }

}  // namespace

T3 radius_edges(const at::Tensor& xa, const at::Tensor& xb, const at::Tensor& ptr_a,
                const at::Tensor& ptr_b, double r, int64_t max_neighbors, int64_t max_edges) {
  static const auto h =
      op<T3(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, double,
            int64_t, int64_t)>("eswn_ops::radius_edges");
  return h.call(xa, xb, ptr_a, ptr_b, r, max_neighbors, max_edges);
}

T2 radius_edges_backward(const at::Tensor& grad_dist, const at::Tensor& xa, const at::Tensor& xb,
                         const at::Tensor& src, const at::Tensor& dst, const at::Tensor& dist) {
  static const auto h =
      op<T2(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
            const at::Tensor&, const at::Tensor&)>("eswn_ops::radius_edges_backward");
  return h.call(grad_dist, xa, xb, src, dst, dist);
}

T2 segment_max(const at::Tensor& x, const at::Tensor& ptr, const OptT& perm) {
  static const auto h =
      op<T2(const at::Tensor&, const at::Tensor&, const OptT&)>("eswn_ops::segment_max");
  return h.call(x, ptr, perm);
}

at::Tensor segment_max_backward(const at::Tensor& grad_out, const at::Tensor& arg,
                                int64_t num_rows) {
  static const auto h = op<at::Tensor(const at::Tensor&, const at::Tensor&, c10::SymInt)>(
      "eswn_ops::segment_max_backward");
  return h.call(grad_out, arg, c10::SymInt(num_rows));
}

T2 linear_segment_max(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                      const at::Tensor& ptr, const OptT& perm) {
  static const auto h = op<T2(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                              const at::Tensor&, const OptT&)>("eswn_ops::linear_segment_max");
  return h.call(x, weight, bias, ptr, perm);
}

T3 linear_segment_max_backward(const at::Tensor& grad_out, const at::Tensor& arg,
                               const at::Tensor& x, const at::Tensor& weight) {
  static const auto h =
      op<T3(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&)>(
          "eswn_ops::linear_segment_max_backward");
  return h.call(grad_out, arg, x, weight);
}

at::Tensor segment_mean_gather(const at::Tensor& x, const at::Tensor& ptr, const OptT& perm) {
  static const auto h = op<at::Tensor(const at::Tensor&, const at::Tensor&, const OptT&)>(
      "eswn_ops::segment_mean_gather");
  return h.call(x, ptr, perm);
}

at::Tensor segment_softmax(const at::Tensor& x, const at::Tensor& ptr, const OptT& perm,
                           bool log) {
  static const auto h =
      op<at::Tensor(const at::Tensor&, const at::Tensor&, const OptT&, bool)>(
          "eswn_ops::segment_softmax");
  at::Tensor out = h.call(as_2d(x), ptr, perm, log);
  return x.dim() == 1 ? out.squeeze(1) : out;
}

at::Tensor segment_softmax_backward(const at::Tensor& grad_out, const at::Tensor& out,
                                    const at::Tensor& ptr, const OptT& perm, bool log) {
  static const auto h =
      op<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&, const OptT&,
                    bool)>("eswn_ops::segment_softmax_backward");
  at::Tensor g = h.call(as_2d(grad_out), as_2d(out), ptr, perm, log);
  return grad_out.dim() == 1 ? g.squeeze(1) : g;
}

}  // namespace eswn_ops
