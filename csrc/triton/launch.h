// Launching kernels that Triton compiled, from C++ (the "native" launch of the Triton ops).
//
// Why: at the training size (E = 262,144) a Triton segment op's kernel runs 6-20 us on an H100
// but its Python host path took 38-74 us a call (benchmarks/host_profile.py, 2026-12-24),
// against 22-31 us for the compiled CUDA op, whose host path is C++. The Python path's cost is
// the op body (checks, allocations, the tile choice) and the launch through Triton's launcher.
// Here the same body runs in C++ and launches the CUfunction that Triton compiled and loaded
// for that call's specialization, through the driver API.
//
// How a kernel gets here: the first call of a given specialization goes through the Python
// path, which compiles (or finds) the kernel; eswn_ops/triton/_native.py then registers the
// kernel's CUfunction under the key that this C++ path computed for the same inputs, but only
// after checking that the Python launch was exactly the launch planned here (kernel, argument
// classes, constexprs, warps, grid and integer arguments; `Launch::check`). A key names
// everything Triton specializes a kernel on (pointer dtypes and 16-byte alignment; per
// integer: == 1, divisible by 16, 32- or 64-bit), so a hit is a kernel compiled for that call.
//
// Nothing here needs the CUDA toolkit at build time: the driver is opened with dlopen
// (libcuda.so.1, loaded by any CUDA torch), the stream is the generic c10::Stream's handle.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/core/Device.h>

#include <cstdint>
#include <string>
#include <vector>

namespace eswn_ops {
namespace triton_native {

// A kernel that Triton compiled and loaded, as registered and launched; a null function marks
// a key refused by the Python side
struct Kernel {
  void* function = nullptr;
  int num_warps = 0;
  int shared = 0;
  std::string params;  // per runtime argument: see register_kernel
};

// One planned launch: builds the key as the kernel's runtime arguments and constexprs are
// added in the kernel's parameter order, then launches the registered kernel, if any.
class Launch {
 public:
  Launch(const char* kernel, c10::DeviceIndex device);

  void tensor(const at::Tensor& t);        // a pointer argument
  // an output not allocated yet, keyed as 16-byte aligned (every fresh CUDA allocation is);
  // returns its slot for bind()
  int output(c10::ScalarType dtype);
  void bind(int slot, const at::Tensor& t);
  void integer(int64_t v);                 // an integer runtime argument
  void constant(const char* name, int64_t v);
  void flag(const char* name, bool v);
  void text(const char* name, const std::string& v);
  void warps(int num_warps);
  void grid(int64_t x, int64_t y = 1, int64_t z = 1);

  const std::string& key() const { return key_; }
  // the key, the grid and the integer values: what the Python launch must equal to register
  std::string check() const;
  enum class Found { kHit, kMissing, kRefused };
  // looks the key up: a registered kernel (kept for launch()), none yet, or one that the
  // Python side refused to register (its launch differed from this plan: leave it to Python)
  Found find();
  // launches the kernel find() found on the device's current stream
  void launch() const;

 private:
  struct Arg {
    void* ptr;
    int64_t value;
    bool is_ptr;
  };
  Kernel kernel_;
  std::string key_;
  std::string consts_;
  std::vector<Arg> args_;
  int64_t grid_[3] = {1, 1, 1};
  c10::DeviceIndex device_;
};

// params: one character per runtime argument, in order: 'p' a pointer, 'i' an int32, 'l' an
// int64, '-' an argument Triton specialized away (an integer equal to 1)
void register_kernel(const std::string& key, uint64_t function, int num_warps, int shared,
                     const std::string& params);
// marks the key as served by the Python path only (find() answers kRefused)
void refuse_kernel(const std::string& key);
int64_t registered_count();
void clear_registry();

// Triton's specialization class of an integer argument (eswn_ops/triton/_launch.int_class)
int int_class(int64_t v);
// the dtype code used in keys (eswn_ops/triton/_native._DTYPE)
const char* dtype_code(c10::ScalarType t);

}  // namespace triton_native
}  // namespace eswn_ops
