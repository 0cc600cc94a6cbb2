// The registry of Triton-compiled kernels and their launch through the driver (launch.h).
#include "triton/launch.h"

#include <c10/core/DeviceGuard.h>
#include <c10/core/Stream.h>
#include <c10/core/impl/VirtualGuardImpl.h>
#include <c10/util/Exception.h>

#include <dlfcn.h>

#include <mutex>
#include <shared_mutex>
#include <unordered_map>

namespace eswn_ops {
namespace triton_native {
namespace {

// Read on every call, written once per specialization: a shared lock keeps reads parallel.
std::shared_mutex registry_mutex;
std::unordered_map<std::string, Kernel>& registry() {
  static auto* r = new std::unordered_map<std::string, Kernel>();  // never destroyed: kernels
  return *r;                                                       // may launch at exit
}

// The driver entry points, resolved once from the libcuda that CUDA torch has loaded. The
// signatures are the driver API's (CUfunction and CUstream are pointers, CUresult an int).
using LaunchFn = int (*)(void*, unsigned, unsigned, unsigned, unsigned, unsigned, unsigned,
                         unsigned, void*, void**, void**);
using ErrorFn = int (*)(int, const char**);
struct Driver {
  LaunchFn launch = nullptr;
  ErrorFn error_string = nullptr;
};
const Driver& driver() {
  static const Driver d = [] {
    Driver out;
    void* h = dlopen("libcuda.so.1", RTLD_NOW | RTLD_NOLOAD);
    if (h == nullptr) h = dlopen("libcuda.so.1", RTLD_NOW);
    if (h != nullptr) {
      out.launch = reinterpret_cast<LaunchFn>(dlsym(h, "cuLaunchKernel"));
      out.error_string = reinterpret_cast<ErrorFn>(dlsym(h, "cuGetErrorString"));
    }
    return out;
  }();
  return d;
}

}  // namespace

const char* dtype_code(c10::ScalarType t) {
  switch (t) {
    case c10::ScalarType::Float: return "f4";
    case c10::ScalarType::Double: return "f8";
    case c10::ScalarType::Half: return "f2";
    case c10::ScalarType::BFloat16: return "bf";
    case c10::ScalarType::Int: return "i4";
    case c10::ScalarType::Long: return "i8";
    default: return "??";
  }
}

int int_class(int64_t v) {
  if (v == 1) return 1;
  const bool odd16 = (v & 15) != 0;
  if (v >= -(int64_t(1) << 31) && v < (int64_t(1) << 31)) return odd16 ? 2 : 3;
  return odd16 ? 4 : 5;
}

Launch::Launch(const char* kernel, c10::DeviceIndex device) : device_(device) {
  key_.reserve(160);
  key_ += kernel;
  key_ += "|d";
  key_ += std::to_string(device);
  key_ += '|';
}

void Launch::tensor(const at::Tensor& t) {
  void* p = t.data_ptr();
  key_ += 't';
  key_ += dtype_code(t.scalar_type());
  key_ += (reinterpret_cast<uintptr_t>(p) & 15) == 0 ? "a," : "u,";
  args_.push_back({p, 0, true});
}

void Launch::integer(int64_t v) {
  key_ += 'i';
  key_ += char('0' + int_class(v));
  key_ += ',';
  args_.push_back({nullptr, v, false});
}

void Launch::constant(const char* name, int64_t v) {
  consts_ += name;
  consts_ += '=';
  consts_ += std::to_string(v);
  consts_ += ';';
}

void Launch::flag(const char* name, bool v) {
  consts_ += name;
  consts_ += v ? "=T;" : "=F;";
}

void Launch::text(const char* name, const std::string& v) {
  consts_ += name;
  consts_ += '=';
  consts_ += v;
  consts_ += ';';
}

void Launch::warps(int num_warps) {
  key_ += '|';
  key_ += consts_;
  key_ += "|nw=";
  key_ += std::to_string(num_warps);
}

void Launch::grid(int64_t x, int64_t y, int64_t z) {
  grid_[0] = x;
  grid_[1] = y;
  grid_[2] = z;
}

std::string Launch::check() const {
  std::string s = key_;
  s += "#g=" + std::to_string(grid_[0]) + "," + std::to_string(grid_[1]) + "," +
       std::to_string(grid_[2]) + "#v=";
  bool first = true;
  for (const Arg& a : args_) {
    if (a.is_ptr) continue;
    if (!first) s += ',';
    s += std::to_string(a.value);
    first = false;
  }
  return s;
}

Launch::Found Launch::find() {
  std::shared_lock<std::shared_mutex> lock(registry_mutex);
  auto it = registry().find(key_);
  if (it == registry().end()) return Found::kMissing;
  if (it->second.function == nullptr) return Found::kRefused;
  kernel_ = it->second;
  return Found::kHit;
}

int Launch::output(c10::ScalarType dtype) {
  key_ += 't';
  key_ += dtype_code(dtype);
  key_ += "a,";
  args_.push_back({nullptr, 0, true});
  return static_cast<int>(args_.size()) - 1;
}

void Launch::bind(int slot, const at::Tensor& t) {
  TORCH_CHECK((reinterpret_cast<uintptr_t>(t.data_ptr()) & 15) == 0,
              "eswn_ops: an output allocation is not 16-byte aligned");
  args_[slot].ptr = t.data_ptr();
}

void Launch::launch() const {
  const Kernel& e = kernel_;
  TORCH_CHECK(e.function != nullptr, "eswn_ops: launch() without a kernel found");
  TORCH_CHECK(e.params.size() == args_.size(), "eswn_ops: Triton kernel ", key_, " takes ",
              e.params.size(), " runtime arguments, the launch has ", args_.size());
  TORCH_CHECK(grid_[0] < (int64_t(1) << 31) && grid_[1] < 65536 && grid_[2] < 65536,
              "eswn_ops: grid (", grid_[0], ", ", grid_[1], ", ", grid_[2],
              ") exceeds the CUDA limits");
  const Driver& d = driver();
  TORCH_CHECK(d.launch != nullptr, "eswn_ops: cuLaunchKernel not found in libcuda.so.1");
  // values the kernel reads through its parameter array: int32 copies where it takes int32,
  // and the two scratch pointers every Triton kernel takes last (both null: registration
  // admits only kernels that need no scratch)
  int32_t i32[16];
  void* params[24];
  int n = 0, k = 0;
  for (size_t j = 0; j < args_.size(); ++j) {
    const char kind = e.params[j];
    const Arg& a = args_[j];
    if (kind == '-') continue;
    TORCH_CHECK((kind == 'p') == a.is_ptr, "eswn_ops: argument ", j, " of ", key_,
                " does not match the kernel's parameters");
    if (kind == 'p') {
      params[n++] = const_cast<void**>(&a.ptr);
    } else if (kind == 'i') {
      i32[k] = static_cast<int32_t>(a.value);
      params[n++] = &i32[k++];
    } else {
      params[n++] = const_cast<int64_t*>(&a.value);
    }
  }
  static void* null_scratch = nullptr;
  params[n++] = &null_scratch;
  params[n++] = &null_scratch;
  const c10::Device dev(c10::DeviceType::CUDA, device_);
  c10::DeviceGuard guard(dev);
  const c10::impl::VirtualGuardImpl impl(c10::DeviceType::CUDA);
  void* stream = impl.getStream(dev).native_handle();
  const int rc = d.launch(e.function, unsigned(grid_[0]), unsigned(grid_[1]), unsigned(grid_[2]),
                          unsigned(32 * e.num_warps), 1, 1, unsigned(e.shared), stream, params,
                          nullptr);
  if (rc != 0) {
    const char* msg = "unknown error";
    if (d.error_string != nullptr) d.error_string(rc, &msg);
    TORCH_CHECK(false, "eswn_ops: launch of Triton kernel ", key_, " failed: ", msg, " (", rc,
                ")");
  }
}

void register_kernel(const std::string& key, uint64_t function, int num_warps, int shared,
                     const std::string& params) {
  TORCH_CHECK(function != 0, "eswn_ops: a null CUfunction for ", key);
  TORCH_CHECK(params.size() <= 16, "eswn_ops: too many kernel arguments for ", key);
  TORCH_CHECK(num_warps > 0 && shared >= 0, "eswn_ops: bad launch settings for ", key);
  for (char c : params)
    TORCH_CHECK(c == 'p' || c == 'i' || c == 'l' || c == '-', "eswn_ops: bad params ", params);
  std::unique_lock<std::shared_mutex> lock(registry_mutex);
  registry()[key] = Kernel{reinterpret_cast<void*>(function), num_warps, shared, params};
}

void refuse_kernel(const std::string& key) {
  std::unique_lock<std::shared_mutex> lock(registry_mutex);
  registry()[key] = Kernel{};
}

int64_t registered_count() {
  std::shared_lock<std::shared_mutex> lock(registry_mutex);
  return static_cast<int64_t>(registry().size());
}

void clear_registry() {
  std::unique_lock<std::shared_mutex> lock(registry_mutex);
  registry().clear();
}

}  // namespace triton_native
}  // namespace eswn_ops
