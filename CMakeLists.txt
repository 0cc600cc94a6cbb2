# CMake build of the eswn_ops C++ library for LibTorch users (the Python package is built by
# setup.py instead). Produces the shared library `eswn_ops` (the op registrations, the CPU
# kernels and the C++ API of csrc/include/eswn_ops/eswn_ops.h) and installs it with an exported
# CMake package, so that a consumer can do
#
#   find_package(eswn_ops REQUIRED)        # also finds Torch
#   target_link_libraries(app PRIVATE eswn_ops::eswn_ops)
#
# Configure with the Torch of a Python environment:
#   cmake -S . -B build -G Ninja \
#     -DCMAKE_PREFIX_PATH=$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')
#   cmake --build build && (cd build && ctest --output-on-failure)
#   cmake --install build --prefix /some/prefix
#
# Options: ESWN_WITH_CUDA (OFF) adds csrc/cuda/*.cu (needs a CUDA build of Torch and a CUDA
# toolkit; architectures from CMAKE_CUDA_ARCHITECTURES, default 90); ESWN_BUILD_TESTS (ON when
# this is the top-level project) builds csrc/tests/test_ops.cpp and registers it with CTest.
cmake_minimum_required(VERSION 3.18)
project(eswn_ops VERSION 0.1.0 LANGUAGES CXX)

option(ESWN_WITH_CUDA "Build the CUDA kernels (csrc/cuda/*.cu)" OFF)
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR)
  set(_eswn_top ON)
else()
  set(_eswn_top OFF)
endif()
option(ESWN_BUILD_TESTS "Build the C++ test program (ctest)" ${_eswn_top})

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

if(ESWN_WITH_CUDA)
  if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    set(CMAKE_CUDA_ARCHITECTURES 90)
  endif()
  # the same (shared) CUDA runtime as libtorch_cuda, not a second, static one
  if(NOT DEFINED CMAKE_CUDA_RUNTIME_LIBRARY)
    set(CMAKE_CUDA_RUNTIME_LIBRARY Shared)
  endif()
  enable_language(CUDA)
endif()

find_package(Torch REQUIRED)
find_package(OpenMP COMPONENTS CXX)

# The sources are C++17. Recent Torch headers ask for C++20 (the `torch` target records it);
# use the newer of the two so that Torch's headers compile cleanly.
set(ESWN_CXX_STANDARD 17)
if(TARGET torch)
  get_target_property(_torch_std torch CXX_STANDARD)
  if(_torch_std AND _torch_std GREATER ESWN_CXX_STANDARD)
    set(ESWN_CXX_STANDARD ${_torch_std})
  endif()
endif()
message(STATUS "eswn_ops: Torch ${Torch_VERSION}, C++${ESWN_CXX_STANDARD}, CUDA ${ESWN_WITH_CUDA}, "
               "OpenMP ${OpenMP_CXX_FOUND}")

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

# Every CPU kernel file; csrc/python_module.cpp (the Python extension module) is not part of
# this library.
file(GLOB ESWN_CPU_SOURCES CONFIGURE_DEPENDS "${PROJECT_SOURCE_DIR}/csrc/cpu/*.cpp")
file(GLOB ESWN_PUBLIC_HEADERS CONFIGURE_DEPENDS "${PROJECT_SOURCE_DIR}/csrc/include/eswn_ops/*.h")

add_library(eswn_ops SHARED
  csrc/registration.cpp
  csrc/api.cpp
  ${ESWN_CPU_SOURCES})
add_library(eswn_ops::eswn_ops ALIAS eswn_ops)

target_include_directories(eswn_ops
  PUBLIC
    $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/csrc/include>
    $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE
    ${PROJECT_SOURCE_DIR}/csrc)
target_compile_features(eswn_ops PUBLIC cxx_std_17)
target_compile_definitions(eswn_ops PRIVATE ESWN_OPS_BUILDING_LIBRARY)
target_link_libraries(eswn_ops PUBLIC torch)
if(OpenMP_CXX_FOUND)
  # at::parallel_for expands to an OpenMP region in the header; without OpenMP it runs serially.
  target_link_libraries(eswn_ops PRIVATE OpenMP::OpenMP_CXX)
endif()
set_target_properties(eswn_ops PROPERTIES
  CXX_STANDARD ${ESWN_CXX_STANDARD}
  CXX_STANDARD_REQUIRED ON
  CXX_EXTENSIONS OFF
  POSITION_INDEPENDENT_CODE ON
  VERSION ${PROJECT_VERSION}
  SOVERSION ${PROJECT_VERSION_MAJOR}
  EXPORT_NAME eswn_ops)
# the installed library finds libtorch where it was found at build time
get_filename_component(ESWN_TORCH_LIBDIR "${TORCH_LIBRARY}" DIRECTORY)
if(NOT APPLE AND NOT WIN32)
  set_target_properties(eswn_ops PROPERTIES INSTALL_RPATH "$ORIGIN;${ESWN_TORCH_LIBDIR}")
endif()

if(ESWN_WITH_CUDA)
  file(GLOB ESWN_CUDA_SOURCES CONFIGURE_DEPENDS "${PROJECT_SOURCE_DIR}/csrc/cuda/*.cu")
  target_sources(eswn_ops PRIVATE ${ESWN_CUDA_SOURCES})
  target_compile_definitions(eswn_ops PRIVATE ESWN_WITH_CUDA=1)
  target_compile_options(eswn_ops PRIVATE
    $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -lineinfo>)
  set_target_properties(eswn_ops PROPERTIES
    CUDA_STANDARD 17  # as setup.py; CMake < 3.26 knows no CUDA20 flag for nvcc
    CUDA_STANDARD_REQUIRED ON
    CUDA_SEPARABLE_COMPILATION OFF)
endif()

# ---- install + exported package -----------------------------------------------------------
set(ESWN_CMAKE_DIR "${CMAKE_INSTALL_LIBDIR}/cmake/eswn_ops")
install(TARGETS eswn_ops
  EXPORT eswn_opsTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR}
  INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES ${ESWN_PUBLIC_HEADERS} DESTINATION "${CMAKE_INSTALL_INCLUDEDIR}/eswn_ops")
install(EXPORT eswn_opsTargets
  NAMESPACE eswn_ops::
  FILE eswn_opsTargets.cmake
  DESTINATION "${ESWN_CMAKE_DIR}")

# eswn_opsConfig.cmake: find Torch (the consumer's CMAKE_PREFIX_PATH / Torch_DIR first, else the
# Torch this library was built against), then the targets.
file(CONFIGURE OUTPUT "${PROJECT_BINARY_DIR}/eswn_opsConfig.cmake" @ONLY CONTENT [=[
# Config file of the eswn_ops package (generated by eswn_ops' CMakeLists.txt).
# Provides the imported target eswn_ops::eswn_ops.
include(CMakeFindDependencyMacro)
if(NOT TARGET torch)
  if(NOT Torch_DIR AND EXISTS "@Torch_DIR@")
    find_package(Torch QUIET)
    if(NOT Torch_FOUND)
      set(Torch_DIR "@Torch_DIR@")
    endif()
  endif()
  find_dependency(Torch)
endif()
include("${CMAKE_CURRENT_LIST_DIR}/eswn_opsTargets.cmake")
set(eswn_ops_WITH_CUDA @ESWN_WITH_CUDA@)
]=])
write_basic_package_version_file("${PROJECT_BINARY_DIR}/eswn_opsConfigVersion.cmake"
  VERSION ${PROJECT_VERSION}
  COMPATIBILITY SameMajorVersion)
install(FILES
  "${PROJECT_BINARY_DIR}/eswn_opsConfig.cmake"
  "${PROJECT_BINARY_DIR}/eswn_opsConfigVersion.cmake"
  DESTINATION "${ESWN_CMAKE_DIR}")

# ---- tests --------------------------------------------------------------------------------
if(ESWN_BUILD_TESTS)
  enable_testing()
  add_executable(eswn_ops_test csrc/tests/test_ops.cpp)
  target_link_libraries(eswn_ops_test PRIVATE eswn_ops::eswn_ops)
  set_target_properties(eswn_ops_test PROPERTIES
    CXX_STANDARD ${ESWN_CXX_STANDARD}
    CXX_STANDARD_REQUIRED ON
    CXX_EXTENSIONS OFF)
  add_test(NAME eswn_ops_test COMMAND eswn_ops_test)
endif()
