// The Python extension module eswn_ops._C. Importing it loads the shared library, whose static
// initialisers register the ops (csrc/registration.cpp and the backend files; they live in
// torch.ops.eswn_ops). The module's own functions are the C++ host path of the Triton backend
// (csrc/triton/, used by eswn_ops/triton/_native.py). Only setup.py builds this file; the CMake
// library for LibTorch users does not.
#include <torch/extension.h>

#include "triton/launch.h"
#include "triton/segment_ops.h"

namespace tn = eswn_ops::triton_native;
namespace py = pybind11;

namespace {

// launched: the outputs (a tensor, or a tuple of two); a miss: the planned launch as a str;
// not handled here: None
py::object to_python(tn::Result r) {
  switch (r.kind) {
    case tn::Result::kLaunched: {
      if (r.outputs.size() == 1) return py::cast(std::move(r.outputs[0]));
      py::tuple t(r.outputs.size());
      for (size_t i = 0; i < r.outputs.size(); ++i) t[i] = py::cast(std::move(r.outputs[i]));
      return std::move(t);
    }
    case tn::Result::kMiss:
      return py::str(r.check);
    default:
      return py::none();
  }
}

tn::SegConfig config_from(const py::dict& d) {
  tn::SegConfig c;
  for (auto item : d) {
    const std::string k = py::cast<std::string>(item.first);
    py::handle v = item.second;
    if (k == "budget") c.budget = py::cast<int64_t>(v);
    else if (k == "row_factor") c.row_factor = py::cast<double>(v);
    else if (k == "min_r") c.min_r = py::cast<int64_t>(v);
    else if (k == "max_r") c.max_r = py::cast<int64_t>(v);
    else if (k == "max_segs") c.max_segs = py::cast<int64_t>(v);
    else if (k == "num_warps") c.num_warps = py::cast<int64_t>(v);
    else if (k == "max_c") c.max_c = py::cast<int64_t>(v);
    else if (k == "min_programs") c.min_programs = py::cast<int64_t>(v);
    else if (k == "default_r") c.default_r = py::cast<int64_t>(v);
    else if (k == "block_k") c.block_k = py::cast<int64_t>(v);
    else if (k == "dot") c.dot = py::cast<std::string>(v);
    else throw py::key_error("eswn_ops: a Triton tile setting the C++ path does not know: " + k);
  }
  return c;
}

using OptT = std::optional<at::Tensor>;

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "eswn_ops compiled kernels (ops live in torch.ops.eswn_ops) and the C++ host path "
            "of the Triton backend";
  m.def("triton_register", &tn::register_kernel, py::arg("key"), py::arg("function"),
        py::arg("num_warps"), py::arg("shared"), py::arg("params"));
  m.def("triton_refuse", &tn::refuse_kernel, py::arg("key"));
  m.def("triton_registered", &tn::registered_count);
  m.def("triton_clear", &tn::clear_registry);
  m.def("triton_set_config", [](const std::string& name, const py::dict& d) {
    tn::set_config(name, config_from(d));
  });
  m.def("triton_segment_max",
        [](const at::Tensor& x, const at::Tensor& ptr, const OptT& perm, bool launch) {
          return to_python(tn::segment_max(x, ptr, perm, launch));
        },
        py::arg("x"), py::arg("ptr"), py::arg("perm") = py::none(), py::arg("launch") = true);
  m.def("triton_linear_segment_max",
        [](const at::Tensor& x, const at::Tensor& w, const at::Tensor& b, const at::Tensor& ptr,
           const OptT& perm, bool launch) {
          return to_python(tn::linear_segment_max(x, w, b, ptr, perm, launch));
        },
        py::arg("x"), py::arg("weight"), py::arg("bias"), py::arg("ptr"),
        py::arg("perm") = py::none(), py::arg("launch") = true);
  m.def("triton_segment_mean_gather",
        [](const at::Tensor& x, const at::Tensor& ptr, const OptT& perm, bool launch) {
          return to_python(tn::segment_mean_gather(x, ptr, perm, launch));
        },
        py::arg("x"), py::arg("ptr"), py::arg("perm") = py::none(), py::arg("launch") = true);
  m.def("triton_segment_softmax",
        [](const at::Tensor& x, const at::Tensor& ptr, const OptT& perm, bool log, bool launch) {
          return to_python(tn::segment_softmax(x, ptr, perm, log, launch));
        },
        py::arg("x"), py::arg("ptr"), py::arg("perm") = py::none(), py::arg("log") = false,
        py::arg("launch") = true);
}
