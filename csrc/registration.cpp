// Every schema of the eswn_ops library, in one place. Backends (csrc/cpu, csrc/cuda) only add
// implementations with TORCH_LIBRARY_IMPL; Python adds fake kernels and autograd
// (eswn_ops/_ops.py). Keep this file and eswn_ops/_ops.py in step.
//
// Conventions shared by every op (see ../shared/DESIGN.md section 2 and docs/ops.md):
//   * ptr: int32 or int64, S+1 monotone offsets with ptr[0] == 0 and ptr[S] == rows.
//   * perm: optional int32 or int64 permutation of the rows; segment s holds rows
//     perm[ptr[s]:ptr[s+1]] (or rows ptr[s]:ptr[s+1] when perm is None).
//   * arg / src / dst outputs are int64.
//   * -1 stands for "None" in the integer options of radius_edges.
#include <torch/library.h>

TORCH_LIBRARY(eswn_ops, m) {
  m.def(
      "radius_edges(Tensor xa, Tensor xb, Tensor ptr_a, Tensor ptr_b, float r, "
      "int max_neighbors=-1, int max_edges=-1) -> (Tensor src, Tensor dst, Tensor dist)");
  m.def(
      "radius_edges_backward(Tensor grad_dist, Tensor xa, Tensor xb, Tensor src, Tensor dst, "
      "Tensor dist) -> (Tensor grad_xa, Tensor grad_xb)");

  m.def("segment_max(Tensor x, Tensor ptr, Tensor? perm=None) -> (Tensor out, Tensor arg)");
  m.def("segment_max_backward(Tensor grad_out, Tensor arg, SymInt num_rows) -> Tensor");

  m.def(
      "linear_segment_max(Tensor x, Tensor weight, Tensor bias, Tensor ptr, Tensor? perm=None) "
      "-> (Tensor out, Tensor arg)");
  m.def(
      "linear_segment_max_backward(Tensor grad_out, Tensor arg, Tensor x, Tensor weight) "
      "-> (Tensor grad_x, Tensor grad_weight, Tensor grad_bias)");

  m.def("segment_mean_gather(Tensor x, Tensor ptr, Tensor? perm=None) -> Tensor");

  m.def("segment_softmax(Tensor x, Tensor ptr, Tensor? perm=None, bool log=False) -> Tensor");
  m.def(
      "segment_softmax_backward(Tensor grad_out, Tensor out, Tensor ptr, Tensor? perm=None, "
      "bool log=False) -> Tensor");
}
