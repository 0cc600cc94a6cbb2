"""Build eswn_ops and its compiled library eswn_ops._C.

CPU kernels are always built. The CUDA kernels are built when torch is a CUDA build, a CUDA
toolkit is found (CUDA_HOME / nvcc) and a GPU is visible, or whenever FORCE_CUDA=1 (for
compiling on a machine without a GPU; the architectures come from TORCH_CUDA_ARCH_LIST,
default 9.0). ESWN_NO_CUDA=1 turns the CUDA part off. Install with
``pip install --no-build-isolation .`` so that the build uses the torch already installed.
"""
import glob
import os

from setuptools import find_packages, setup

import torch
from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension

ROOT = os.path.dirname(os.path.abspath(__file__))


def _want_cuda() -> bool:
    if os.environ.get("ESWN_NO_CUDA", "0") == "1":
        return False
    if os.environ.get("FORCE_CUDA", "0") == "1":
        return True
    return torch.version.cuda is not None and CUDA_HOME is not None and torch.cuda.is_available()


def _extension():
    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731  setuptools wants relative paths
    sources = [rel(p) for p in ["csrc/registration.cpp", "csrc/python_module.cpp"]]
    sources += sorted(rel(p) for p in glob.glob(os.path.join(ROOT, "csrc", "cpu", "*.cpp")))
    # the C++ host path of the Triton ops: needs no CUDA toolkit (the driver is opened at run
    # time), so it is part of every build
    sources += sorted(rel(p) for p in glob.glob(os.path.join(ROOT, "csrc", "triton", "*.cpp")))
    include_dirs = [os.path.join(ROOT, "csrc", "include"), os.path.join(ROOT, "csrc")]
    cxx = ["-O3"]  # the C++ standard is torch's choice (C++17 up to 2.13, C++20 from 2.14)
    link = ["-ldl"]  # dlopen of libcuda.so.1 (csrc/triton/launch.cpp)
    if torch.backends.openmp.is_available():
        # at::parallel_for expands to an OpenMP region in the header; without -fopenmp it
        # silently runs on one thread.
        cxx.append("-fopenmp")
        link.append("-fopenmp")
    if not _want_cuda():
        return CppExtension(
            "eswn_ops._C", sources, include_dirs=include_dirs,
            extra_compile_args={"cxx": cxx}, extra_link_args=link,
        )
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "9.0")
    sources += sorted(rel(p) for p in glob.glob(os.path.join(ROOT, "csrc", "cuda", "*.cu")))
    nvcc = ["-O3", "--expt-relaxed-constexpr", "-lineinfo"]
    return CUDAExtension(
        "eswn_ops._C", sources, include_dirs=include_dirs,
        define_macros=[("ESWN_WITH_CUDA", "1")],
        extra_compile_args={"cxx": cxx, "nvcc": nvcc},
        extra_link_args=link,
    )


setup(
    name="eswn_ops",
    version="0.1.0",
    description="Compiled sparse kernels for Edge-Selective WeaveNet (ESWN) matching",
    packages=find_packages(include=["eswn_ops", "eswn_ops.*"]),
    python_requires=">=3.10",
    install_requires=["torch>=2.5", "numpy"],
    extras_require={
        "test": ["pytest", "hypothesis", "expecttest"],
        "bench": ["tqdm", "matplotlib"],
        "triton": ["triton"],
    },
    ext_modules=[_extension()],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
    zip_safe=False,
)
