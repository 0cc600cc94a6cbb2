// Host entry points of the v2 segment kernels (segment_v2.cuh), defined in segment_v2.cu and
// called from segment_ops.cu: two translation units, so that the v1 and the v2 instantiations
// compile in parallel. Instantiated for float / double values, int32 / int64 ptr and perm.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>
#include <cstdint>
#include <type_traits>

namespace eswn_ops {
namespace cuda {

template <typename scalar_t>
constexpr bool v2_dtype() {
  return std::is_same<scalar_t, float>::value || std::is_same<scalar_t, double>::value;
}

// segment_max / segment_softmax v2: 2 <= C, rows of at most 128 bytes, at least one row.
inline bool v2_rows_ok(int64_t E, int64_t C, size_t elem) {
  return E > 0 && C >= 2 && C * static_cast<int64_t>(elem) <= 128;
}

// linear_segment_max v2: float32 with Cin, Cmid <= 32, float64 with Cin, Cmid <= 16.
template <typename scalar_t>
bool linear_v2_ok(int64_t E, int64_t Cin, int64_t Cmid) {
  const int64_t lim = sizeof(scalar_t) == 4 ? 32 : 16;
  return E > 0 && Cin >= 1 && Cmid >= 1 && Cin <= lim && Cmid <= lim;
}

template <typename scalar_t, typename ptr_t, typename perm_t>
void segment_max_v2_launch(const scalar_t* xp, const ptr_t* pp, const perm_t* qp, scalar_t* op,
                           int64_t* ap, int64_t S, int64_t E, int64_t C, cudaStream_t stream);

template <typename scalar_t, typename ptr_t, typename perm_t>
void segment_softmax_v2_launch(const scalar_t* xp, const ptr_t* pp, const perm_t* qp,
                               scalar_t* op, int64_t S, int64_t E, int64_t C, bool log,
                               cudaStream_t stream);

template <typename scalar_t, typename ptr_t, typename perm_t>
void linear_segment_max_v2_launch(const scalar_t* xp, const scalar_t* wp, const scalar_t* bp,
                                  const ptr_t* pp, const perm_t* qp, scalar_t* op, int64_t* ap,
                                  int64_t S, int64_t E, int64_t Cin64, int64_t Cmid64,
                                  cudaStream_t stream);

}  // namespace cuda
}  // namespace eswn_ops
