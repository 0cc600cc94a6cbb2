// The v2 segment kernels' host launchers (declared in segment_v2_launch.h): grid and shared
// memory from E, C and the device; kernels in segment_v2.cuh. Kept apart from segment_ops.cu so
// that the two translation units compile in parallel.
#include <algorithm>

#include "segment_v2.cuh"
#include "segment_v2_launch.h"
#include "utils.cuh"

namespace eswn_ops {
namespace cuda {
namespace {

// Optional ESWN_SEG_V2_ROWS_PER_WARP (read once): the nominal positions per warp of the v2
// kernels (rounded up to a multiple of 64, at most 65536); unset or 0: chosen from E and the
// device. For tests: v2 results do not depend on it.
int64_t v2_rows_per_warp() {
  static const EnvCount env = env_count("ESWN_SEG_V2_ROWS_PER_WARP");
  TORCH_CHECK_VALUE(env.ok, "ESWN_SEG_V2_ROWS_PER_WARP must be a non-negative integer, got \"",
                    env.text, "\"");
  return env.value;
}

}  // namespace

namespace {

// Launch geometry of the row-wise v2 kernels (segment_max, segment_softmax): vector width,
// shared row stride, lanes per row group, grid and shared memory.
template <typename scalar_t, typename perm_t>
struct RowPlan {
  bool vec;
  int C, CS, G;
  v2::Grid g;
  size_t smem;
};

template <typename scalar_t, typename perm_t>
RowPlan<scalar_t, perm_t> row_plan(const scalar_t* xp, const scalar_t* op, int64_t E, int64_t C) {
  RowPlan<scalar_t, perm_t> p;
  p.vec = use_vec<scalar_t>(C, {xp, op});
  const int VEC = p.vec ? max_vec<scalar_t>() : 1;
  p.C = static_cast<int>(C);
  p.CS = (p.C + VEC - 1) / VEC * VEC;
  p.G = lanes_for(C / VEC);
  p.g = v2::grid_for_rows(E, v2_rows_per_warp());
  p.smem = v2::warp_smem_bytes<scalar_t, perm_t>(p.CS) * v2::kWarps;
  return p;
}

}  // namespace

template <typename scalar_t, typename ptr_t, typename perm_t>
void segment_max_v2_launch(const scalar_t* xp, const ptr_t* pp, const perm_t* qp, scalar_t* op,
                           int64_t* ap, int64_t S, int64_t E, int64_t C, cudaStream_t stream) {
  constexpr int VM = max_vec<scalar_t>();
  const auto p = row_plan<scalar_t, perm_t>(xp, op, E, C);
  auto kfn = p.vec ? v2::segment_max_v2_kernel<scalar_t, ptr_t, perm_t, VM>
                   : v2::segment_max_v2_kernel<scalar_t, ptr_t, perm_t, 1>;
  allow_dynamic_smem(kfn, p.smem);
  kfn<<<p.g.blocks, v2::kThreads, p.smem, stream>>>(xp, pp, qp, op, ap, S, E, p.C, p.CS, p.G,
                                                    p.g.T, p.g.nw);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename scalar_t, typename ptr_t, typename perm_t>
void segment_softmax_v2_launch(const scalar_t* xp, const ptr_t* pp, const perm_t* qp,
                               scalar_t* op, int64_t S, int64_t E, int64_t C, bool log,
                               cudaStream_t stream) {
  constexpr int VM = max_vec<scalar_t>();
  const auto p = row_plan<scalar_t, perm_t>(xp, op, E, C);
  auto kfn = p.vec ? v2::segment_softmax_v2_kernel<scalar_t, ptr_t, perm_t, VM>
                   : v2::segment_softmax_v2_kernel<scalar_t, ptr_t, perm_t, 1>;
  allow_dynamic_smem(kfn, p.smem);
  kfn<<<p.g.blocks, v2::kThreads, p.smem, stream>>>(xp, pp, qp, op, S, E, p.C, p.CS, p.G,
                                                    p.g.T, p.g.nw, log);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename scalar_t, typename ptr_t, typename perm_t>
void linear_segment_max_v2_launch(const scalar_t* xp, const scalar_t* wp, const scalar_t* bp,
                                  const ptr_t* pp, const perm_t* qp, scalar_t* op, int64_t* ap,
                                  int64_t S, int64_t E, int64_t Cin64, int64_t Cmid64,
                                  cudaStream_t stream) {
  constexpr int VM = max_vec<scalar_t>();
  const int Cin = static_cast<int>(Cin64);
  const int Cmid = static_cast<int>(Cmid64);
  const bool vec = use_vec<scalar_t>(Cin, {xp});
  const int CM = Cmid <= 16 ? 16 : 32;
  // Row stride of the shared row buffer: holds a row of x and then its y (CM values); for
  // 16-byte rows an odd number of 16-byte units, else an odd number of elements (conflict-free
  // lane-per-row shared loads).
  int CS;
  if (vec) {
    CS = std::max((Cin + VM - 1) / VM * VM, CM);
    if (((static_cast<size_t>(CS) * sizeof(scalar_t)) / 16) % 2 == 0) CS += VM;
  } else {
    CS = std::max(Cin, CM) | 1;
  }
  const v2::Grid g = v2::grid_for_rows(E, v2_rows_per_warp());
  const size_t smem = v2::linear_v2_weight_bytes<scalar_t>(Cin, CM) +
                      v2::warp_smem_bytes<scalar_t, perm_t>(CS) * v2::kWarps;
  const size_t optin = at::cuda::getCurrentDeviceProperties()->sharedMemPerBlockOptin;
  TORCH_CHECK(smem <= optin, "linear_segment_max (CUDA v2): ", smem,
              " bytes of shared memory needed, ", optin, " available");
  auto launch = [&](auto kfn) {
    allow_dynamic_smem(kfn, smem);
    kfn<<<g.blocks, v2::kThreads, smem, stream>>>(xp, wp, bp, pp, qp, op, ap, S, E, Cin, Cmid,
                                                  CS, g.T, g.nw);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if constexpr (sizeof(scalar_t) == 4) {
    if (CM == 16) {
      if (vec) launch(v2::linear_segment_max_v2_kernel<scalar_t, ptr_t, perm_t, VM, 16>);
      else launch(v2::linear_segment_max_v2_kernel<scalar_t, ptr_t, perm_t, 1, 16>);
    } else {
      if (vec) launch(v2::linear_segment_max_v2_kernel<scalar_t, ptr_t, perm_t, VM, 32>);
      else launch(v2::linear_segment_max_v2_kernel<scalar_t, ptr_t, perm_t, 1, 32>);
    }
  } else {
    if (vec) launch(v2::linear_segment_max_v2_kernel<scalar_t, ptr_t, perm_t, VM, 16>);
    else launch(v2::linear_segment_max_v2_kernel<scalar_t, ptr_t, perm_t, 1, 16>);
  }
}

#define INSTANTIATE(scalar_t, ptr_t, perm_t)                                                      \
  template void segment_max_v2_launch<scalar_t, ptr_t, perm_t>(                                   \
      const scalar_t*, const ptr_t*, const perm_t*, scalar_t*, int64_t*, int64_t, int64_t,         \
      int64_t, cudaStream_t);                                                                      \
  template void segment_softmax_v2_launch<scalar_t, ptr_t, perm_t>(                               \
      const scalar_t*, const ptr_t*, const perm_t*, scalar_t*, int64_t, int64_t, int64_t, bool,    \
      cudaStream_t);                                                                               \
  template void linear_segment_max_v2_launch<scalar_t, ptr_t, perm_t>(                            \
      const scalar_t*, const scalar_t*, const scalar_t*, const ptr_t*, const perm_t*, scalar_t*,   \
      int64_t*, int64_t, int64_t, int64_t, int64_t, cudaStream_t);
  INSTANTIATE(float, int32_t, int32_t)
  INSTANTIATE(float, int32_t, int64_t)
  INSTANTIATE(float, int64_t, int32_t)
  INSTANTIATE(float, int64_t, int64_t)
  INSTANTIATE(double, int32_t, int32_t)
  INSTANTIATE(double, int32_t, int64_t)
  INSTANTIATE(double, int64_t, int32_t)
  INSTANTIATE(double, int64_t, int64_t)
#undef INSTANTIATE

}  // namespace cuda
}  // namespace eswn_ops
