// The CPU implementations of the "_call" ops of rnnctl's hand-written kernels
// (rnnctl.sim.handwritten.CALL_OPS: rigid_terms_call, spd_solve_call, sensitivity_nest_call),
// through which the compiled scan calls the kernels (rnnctl.sim.scan.HAND_SCAN, issue 18).
//
// Why in C++: inductor's C++ wrapper calls an op through the dispatcher in every step of the
// scan's loop, and an op implemented in Python costs the GIL and the interpreter each time
// (several times a kernel's own work at small batches: docs/speed.md, fourteenth session).
// Here a call is a lookup of the kernel and one C call.
//
// Each op takes the kernel's tensors in the kernel's order, the path of the library built for
// their configuration (rnnctl.sim.rigid.library, .solve.library, .nest.library: its "kernel"
// is loaded once a process, by dlopen) and the element count each tensor must have (what the
// library was built for); every tensor must be a contiguous CPU tensor of the first one's
// dtype, float32 or float64. The schemas are defined from Python (rnnctl.sim.handwritten), so
// that dynamo traces the ops before this library is built.
//
// Against torch's stable ABI (torch/csrc/stable, torch 2.10 and later: strings and lists in a
// boxed call), not torch/library.h: the build then takes a fraction of the time, and a cold
// compile builds this file on the second core while dynamo traces.
#define TORCH_TARGET_VERSION (((0ULL + 2) << 56) | ((0ULL + 10) << 48))
#include <torch/csrc/stable/library.h>
#include <torch/csrc/stable/tensor.h>

#include <dlfcn.h>

#include <array>
#include <atomic>
#include <cstdint>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

namespace {

using torch::stable::Tensor;
using torch::headeronly::ScalarType;

std::mutex lock;
std::unordered_map<std::string, void*> kernels;  // a library's path -> its "kernel"
std::atomic<long long> counts[3];  // calls of each op (rnnctl_calls_count: what the tests ask)

void* kernel_of(const std::string& path) {
  std::lock_guard<std::mutex> hold(lock);
  auto found = kernels.find(path);
  if (found != kernels.end()) return found->second;
  void* handle = dlopen(path.c_str(), RTLD_NOW | RTLD_LOCAL);
  STD_TORCH_CHECK(handle != nullptr, "rnnctl: cannot load the kernel library ", path, ": ", dlerror());
  void* fn = dlsym(handle, "kernel");
  STD_TORCH_CHECK(fn != nullptr, "rnnctl: the library ", path, " has no kernel");
  kernels.emplace(path, fn);
  return fn;
}

const char* dtype_name(ScalarType t) {
  return t == ScalarType::Double ? "float64" : t == ScalarType::Float ? "float32" : "a dtype other than float32/64";
}

template <size_t N>
std::array<void*, N> pointers(const char* op, const std::array<const Tensor*, N>& ts,
                              const std::vector<int64_t>& numels) {
  STD_TORCH_CHECK(numels.size() == N, "rnnctl::", op, ": ", N, " element counts expected, got ", numels.size());
  const ScalarType dtype = ts[0]->scalar_type();
  STD_TORCH_CHECK(dtype == ScalarType::Double || dtype == ScalarType::Float, "rnnctl::", op,
                  ": float32 or float64 tensors, not ", dtype_name(dtype));
  std::array<void*, N> out;
  for (size_t i = 0; i < N; ++i) {
    const Tensor& t = *ts[i];
    const bool contiguous = t.is_contiguous();
    STD_TORCH_CHECK(t.is_cpu() && contiguous && t.scalar_type() == dtype && t.numel() == numels[i], "rnnctl::", op,
                    ": argument ", i, " must be a contiguous CPU tensor of ", numels[i], " elements of ",
                    dtype_name(dtype), ", not ", t.numel(), " of ", dtype_name(t.scalar_type()),
                    t.is_cpu() ? " on the CPU" : " off the CPU", " (contiguous: ", contiguous ? "yes" : "no", ")");
    out[i] = t.data_ptr();
  }
  return out;
}

void rigid_terms_call(Tensor q, Tensor qd, Tensor scale, Tensor M, Tensor bias, std::string library,
                      std::vector<int64_t> numels) {
  auto p = pointers<5>("rigid_terms_call", {&q, &qd, &scale, &M, &bias}, numels);
  counts[0].fetch_add(1, std::memory_order_relaxed);
  reinterpret_cast<void (*)(void*, void*, void*, void*, void*)>(kernel_of(library))(p[0], p[1], p[2], p[3], p[4]);
}

void spd_solve_call(Tensor M, Tensor rhs, Tensor x, std::string library, std::vector<int64_t> numels) {
  auto p = pointers<3>("spd_solve_call", {&M, &rhs, &x}, numels);
  counts[1].fetch_add(1, std::memory_order_relaxed);
  reinterpret_cast<void (*)(void*, void*, void*)>(kernel_of(library))(p[0], p[1], p[2]);
}

void sensitivity_nest_call(Tensor V, Tensor W, Tensor h, Tensor P1, Tensor P2, Tensor P, Tensor terms, Tensor S,
                           std::string library, std::vector<int64_t> numels) {
  auto p = pointers<8>("sensitivity_nest_call", {&V, &W, &h, &P1, &P2, &P, &terms, &S}, numels);
  counts[2].fetch_add(1, std::memory_order_relaxed);
  reinterpret_cast<void (*)(void*, void*, void*, void*, void*, void*, void*, void*)>(kernel_of(library))(
      p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]);
}

}  // namespace

// How many times op i (0 rigid_terms_call, 1 spd_solve_call, 2 sensitivity_nest_call) ran in
// this process.
extern "C" long long rnnctl_calls_count(int i) { return (i >= 0 && i < 3) ? counts[i].load() : -1; }

STABLE_TORCH_LIBRARY_IMPL(rnnctl, CPU, m) {
  m.impl("rigid_terms_call", TORCH_BOX(&rigid_terms_call));
  m.impl("spd_solve_call", TORCH_BOX(&spd_solve_call));
  m.impl("sensitivity_nest_call", TORCH_BOX(&sensitivity_nest_call));
}
