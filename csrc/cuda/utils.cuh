// Shared helpers of the CUDA backend: dispatch, launch geometry, guarded index access,
// vector loads. Only included by csrc/cuda/*.cu (and the per-op headers).
#pragma once

#include <ATen/ATen.h>
#include <ATen/AccumulateType.h>
#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/util/Exception.h>

#include <cuda_runtime.h>
#include <cerrno>
#include <cstdint>
#include <cstdlib>
#include <map>
#include <mutex>
#include <string>
#include <type_traits>
#include <utility>

namespace eswn_ops {
namespace cuda {

constexpr int kWarpSize = 32;
constexpr unsigned kFullMask = 0xffffffffu;

// Feature dtypes (float32, float64, float16, bfloat16).
#define ESWN_DISPATCH_FEATURES(TYPE, NAME, ...) \
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, TYPE, NAME, __VA_ARGS__)

// Index dtypes: binds ALIAS to int32_t or int64_t and runs the statements that follow.
#define ESWN_DISPATCH_INDEX(STYPE, ALIAS, NAME, ...)                                   \
  do {                                                                                 \
    const at::ScalarType eswn_st_ = (STYPE);                                           \
    if (eswn_st_ == at::kInt) {                                                        \
      using ALIAS = int32_t;                                                           \
      __VA_ARGS__;                                                                     \
    } else if (eswn_st_ == at::kLong) {                                                \
      using ALIAS = int64_t;                                                           \
      __VA_ARGS__;                                                                     \
    } else {                                                                           \
      TORCH_CHECK_TYPE(false, NAME, " must be int32 or int64, got ", eswn_st_);        \
    }                                                                                  \
  } while (0)

template <typename scalar_t>
using acc_t = at::acc_type<scalar_t, /*is_cuda=*/true>;

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Number of blocks for `work` items at `per_block` items per block, at least 1, capped (the
// kernels are grid-stride loops). Callers never launch when work == 0.
inline unsigned grid_for(int64_t work, int64_t per_block, int64_t cap = (int64_t{1} << 20)) {
  int64_t g = ceil_div(work, per_block);
  if (g < 1) g = 1;
  if (g > cap) g = cap;
  return static_cast<unsigned>(g);
}

// An environment setting read as a non-negative decimal integer. `set` is false when the
// variable is unset or empty (the caller keeps its default); `ok` is false when it is set to
// anything else than such a number, or to one past the int64 range, and `text` keeps what was
// there for the caller's message.
struct EnvCount {
  bool set = false;
  bool ok = true;
  int64_t value = 0;
  std::string text;
};

inline EnvCount env_count(const char* name) {
  EnvCount r;
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return r;
  r.set = true;
  r.text = v;
  char* end = nullptr;
  errno = 0;
  const long long n = std::strtoll(v, &end, 10);
  r.ok = end != v && *end == '\0' && errno != ERANGE && n >= 0;
  if (r.ok) r.value = static_cast<int64_t>(n);
  return r;
}

inline bool aligned16(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 15u) == 0; }

// Lets kernel kfn use `bytes` of dynamic shared memory on the current device (above the 48 KB
// default a kernel must opt in), and with max_carveout asks for the largest shared-memory
// carveout. cudaFuncSetAttribute is a driver call on the host path of every launch, so each
// (kernel, device) is set once, and again only for a larger size.
template <typename K>
inline void allow_dynamic_smem(K kfn, size_t bytes, bool max_carveout = false) {
  if (bytes <= 48 * 1024 && !max_carveout) return;
  struct Set {
    size_t bytes = 48 * 1024;
    bool carveout = false;
  };
  static std::mutex mu;
  static std::map<std::pair<const void*, int>, Set> done;
  int dev = 0;
  C10_CUDA_CHECK(cudaGetDevice(&dev));
  std::lock_guard<std::mutex> lock(mu);
  Set& d = done[{reinterpret_cast<const void*>(kfn), dev}];
  if (bytes > d.bytes) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(kfn, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                        static_cast<int>(bytes)));
    d.bytes = bytes;
  }
  if (max_carveout && !d.carveout) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(kfn, cudaFuncAttributePreferredSharedMemoryCarveout,
                                        static_cast<int>(cudaSharedmemCarveoutMaxShared)));
    d.carveout = true;
  }
}

inline void check_cuda_tensor(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.is_cuda(), name, " must be a CUDA tensor, got ", t.device());
}

// ---- device helpers --------------------------------------------------------------------

// Grid-stride loops, one thread per item: for (i = thread_first(); i < n; i += thread_step()),
// or one warp per item: for (i = warp_first(); i < n; i += warp_step()).
__device__ __forceinline__ int64_t thread_first() {
  return static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
}
__device__ __forceinline__ int64_t thread_step() {
  return static_cast<int64_t>(gridDim.x) * blockDim.x;
}
__device__ __forceinline__ int64_t warp_first() {
  return static_cast<int64_t>(blockIdx.x) * (blockDim.x >> 5) + (threadIdx.x >> 5);
}
__device__ __forceinline__ int64_t warp_step() {
  return static_cast<int64_t>(gridDim.x) * (blockDim.x >> 5);
}

// Segment s = positions [lo, hi), clamped into [0, E] whatever ptr holds.
template <typename ptr_t>
__device__ __forceinline__ void seg_bounds(const ptr_t* __restrict__ ptr, int64_t s, int64_t E,
                                           int64_t& lo, int64_t& hi) {
  int64_t a = static_cast<int64_t>(ptr[s]);
  int64_t b = static_cast<int64_t>(ptr[s + 1]);
  a = a < 0 ? 0 : (a > E ? E : a);
  b = b < a ? a : (b > E ? E : b);
  lo = a;
  hi = b;
}

// Row of position p (p in [0, E)); -1 when perm[p] is out of range (the row is skipped).
template <typename perm_t>
__device__ __forceinline__ int64_t row_of(const perm_t* __restrict__ perm, int64_t p, int64_t E) {
  if (perm == nullptr) return p;
  const int64_t r = static_cast<int64_t>(perm[p]);
  return (r >= 0 && r < E) ? r : int64_t{-1};
}

template <typename T>
__device__ __forceinline__ bool is_nan(T v) {
  return v != v;
}

template <typename T>
__device__ __forceinline__ T dev_exp(T v);
template <>
__device__ __forceinline__ float dev_exp<float>(float v) { return expf(v); }
template <>
__device__ __forceinline__ double dev_exp<double>(double v) { return exp(v); }
template <typename T>
__device__ __forceinline__ T dev_log(T v);
template <>
__device__ __forceinline__ float dev_log<float>(float v) { return logf(v); }
template <>
__device__ __forceinline__ double dev_log<double>(double v) { return log(v); }
template <typename T>
__device__ __forceinline__ T dev_sqrt(T v);
template <>
__device__ __forceinline__ float dev_sqrt<float>(float v) { return sqrtf(v); }
template <>
__device__ __forceinline__ double dev_sqrt<double>(double v) { return sqrt(v); }
template <typename T>
__device__ __forceinline__ bool dev_isfinite(T v) {
  return isfinite(v);
}

// VEC consecutive elements, loaded / stored as one access (16 bytes when VEC * sizeof == 16).
template <typename scalar_t, int VEC>
struct alignas(sizeof(scalar_t) * VEC) Vec {
  scalar_t v[VEC];
};

template <typename scalar_t, int VEC>
__device__ __forceinline__ Vec<scalar_t, VEC> load_vec(const scalar_t* p) {
  return *reinterpret_cast<const Vec<scalar_t, VEC>*>(p);
}

template <typename scalar_t, int VEC>
__device__ __forceinline__ void store_vec(scalar_t* p, const Vec<scalar_t, VEC>& v) {
  *reinterpret_cast<Vec<scalar_t, VEC>*>(p) = v;
}

// Elements per 16-byte vector.
template <typename scalar_t>
constexpr int max_vec() {
  return static_cast<int>(16 / sizeof(scalar_t));
}

// Pick the vector width for a (rows, C) layout: 16-byte vectors when C allows and every pointer
// involved is 16-byte aligned.
template <typename scalar_t>
inline bool use_vec(int64_t C, std::initializer_list<const void*> ptrs) {
  if (C % max_vec<scalar_t>() != 0) return false;
  for (const void* p : ptrs)
    if (p != nullptr && !aligned16(p)) return false;
  return true;
}

// Lanes per row group: the smallest power of two >= nv, at most 32.
inline int lanes_for(int64_t nv) {
  int g = 1;
  while (g < 32 && g < nv) g <<= 1;
  return g;
}

// Zero the rows of the positions outside [ptr[0], ptr[S]) (rows in no segment). With a valid
// ptr (ptr[0] == 0, ptr[S] == E) every thread exits at once.
template <typename scalar_t, typename ptr_t, typename perm_t>
__global__ void zero_uncovered_rows_kernel(scalar_t* __restrict__ out,
                                           const ptr_t* __restrict__ ptr,
                                           const perm_t* __restrict__ perm, int64_t S, int64_t E,
                                           int64_t C) {
  int64_t first, last, lo_s, hi_s;
  seg_bounds(ptr, 0, E, first, lo_s);
  seg_bounds(ptr, S - 1, E, hi_s, last);
  (void)lo_s;
  (void)hi_s;
  if (last < first) last = first;
  const int64_t n_head = first;
  const int64_t n_tail = E - last;
  const int64_t total = (n_head + n_tail) * C;
  for (int64_t i = thread_first(); i < total; i += thread_step()) {
    const int64_t q = i / C;
    const int64_t c = i - q * C;
    const int64_t p = q < n_head ? q : last + (q - n_head);
    const int64_t row = row_of(perm, p, E);
    if (row >= 0) out[row * C + c] = scalar_t(0);
  }
}

template <typename scalar_t, typename ptr_t, typename perm_t>
inline void launch_zero_uncovered(scalar_t* out, const ptr_t* ptr, const perm_t* perm, int64_t S,
                                  int64_t E, int64_t C, cudaStream_t stream) {
  if (S <= 0 || E <= 0 || C <= 0) return;
  zero_uncovered_rows_kernel<scalar_t, ptr_t, perm_t>
      <<<64, 256, 0, stream>>>(out, ptr, perm, S, E, C);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}


// Calls f(ptr_t{}, perm_t{}) with the index types of ptr and perm (perm absent: int64_t, and
// the kernel gets a null perm pointer).
template <typename F>
inline void dispatch_ptr_perm(const at::Tensor& ptr, const at::Tensor* perm, F&& f) {
  const at::ScalarType pt = ptr.scalar_type();
  const at::ScalarType qt = perm != nullptr ? perm->scalar_type() : at::kLong;
  TORCH_CHECK_TYPE(pt == at::kInt || pt == at::kLong, "ptr must be int32 or int64, got ", pt);
  TORCH_CHECK_TYPE(qt == at::kInt || qt == at::kLong, "perm must be int32 or int64, got ", qt);
  if (pt == at::kInt) {
    if (qt == at::kInt)
      f(int32_t{}, int32_t{});
    else
      f(int32_t{}, int64_t{});
  } else {
    if (qt == at::kInt)
      f(int64_t{}, int32_t{});
    else
      f(int64_t{}, int64_t{});
  }
}

template <typename perm_t>
inline const perm_t* perm_ptr(const at::Tensor* perm) {
  return perm != nullptr ? perm->data_ptr<perm_t>() : nullptr;
}

}  // namespace cuda
}  // namespace eswn_ops
