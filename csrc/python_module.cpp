// The Python extension module eswn_ops._C. Importing it loads the shared library, whose static
// initialisers register the ops (csrc/registration.cpp and the backend files); the module itself
// holds no functions. Only setup.py builds this file; the CMake library for LibTorch users does not.
#include <Python.h>

extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", "eswn_ops compiled kernels (ops live in torch.ops.eswn_ops)",
      -1, nullptr};
  return PyModule_Create(&module_def);
}
}
