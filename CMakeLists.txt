cmake_minimum_required(VERSION 3.25)
project(graphfit LANGUAGES CXX)

option(GRAPHFIT_DEBUG "Build the operators with -O0 -g" OFF)
# The instruction set of the operators (gcc's -march): x86-64-v3 (AVX2 and FMA, every x86-64
# server CPU since 2013-2015) by default, so that a wheel runs on any of them; "native" tunes for
# the building CPU only; "x86-64" runs on any x86-64 CPU, with edge_mlp_max's float32 products
# on CPUs without AVX-512 (Eigen's, vectorised at compile time) 2.4x slower (README, Build).
# graphfit._C refuses to load on a CPU without what it was built for.
set(GRAPHFIT_ARCH "x86-64-v3" CACHE STRING "gcc -march value of the operators, or native")

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c "import torch.utils; print(torch.utils.cmake_prefix_path)"
  OUTPUT_VARIABLE GRAPHFIT_TORCH_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
find_package(Torch REQUIRED CONFIG PATHS "${GRAPHFIT_TORCH_PREFIX}" NO_DEFAULT_PATH)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(nanoflann 1.4 REQUIRED CONFIG)
# The kd-tree code uses the 1.4 API (SearchParams, result sets); 1.5 renamed it.
if(nanoflann_VERSION VERSION_GREATER_EQUAL 1.5)
  message(FATAL_ERROR "graphfit needs nanoflann 1.4.x, found ${nanoflann_VERSION}")
endif()

Python_add_library(_C MODULE WITH_SOABI
  csrc/registration.cpp
  csrc/knn.cpp
  csrc/extract_patches.cpp
  csrc/kdtree.cpp
  csrc/feature_knn.cpp
  csrc/edge_mlp.cpp
  csrc/edge_mlp_train.cpp
  csrc/edge_mlp_train_backward.cpp
  csrc/jet_fit.cpp
  csrc/jet_fit_backward.cpp)
target_include_directories(_C PRIVATE csrc)
# Only libtorch (not libtorch_python) is needed: the ops register through TORCH_LIBRARY.
# OpenMP: at::parallel_for's OpenMP backend is inline in ATen's headers (ParallelOpenMP.h), so
# without it every kernel's parallel loop compiles to a serial one. libgomp resolves to the copy
# that torch has already loaded (same soname), so there is one thread pool.
find_package(OpenMP REQUIRED COMPONENTS CXX)
target_link_libraries(_C PRIVATE torch Eigen3::Eigen nanoflann::nanoflann OpenMP::OpenMP_CXX)
target_compile_definitions(_C PRIVATE EIGEN_DONT_PARALLELIZE)
# The training kernels' selects (leaky ReLU, its derivative, the max-pool) vectorise only where
# gcc may evaluate both sides of a comparison: floating-point operations are assumed not to trap.
set_source_files_properties(csrc/edge_mlp_train.cpp csrc/edge_mlp_train_backward.cpp
  PROPERTIES COMPILE_OPTIONS -fno-trapping-math)

if(GRAPHFIT_DEBUG)
  target_compile_options(_C PRIVATE -O0 -g)
else()
  target_compile_options(_C PRIVATE -O3)
  if(GRAPHFIT_ARCH STREQUAL "native")
    # gcc tunes some AMD EPYC hosts for 128-bit vectors (znver1); their FMA units take 256 bits.
    target_compile_options(_C PRIVATE -march=native -mprefer-vector-width=256)
  else()
    target_compile_options(_C PRIVATE -march=${GRAPHFIT_ARCH})
  endif()
endif()

install(TARGETS _C LIBRARY DESTINATION graphfit)
