// The CPU implementations of the "_call" ops of rnnctl's hand-written kernels
// (rnnctl.sim.handwritten.CALL_OPS: rigid_terms_call, spd_solve_call, sensitivity_nest_call),
// through which the compiled scan calls the kernels (rnnctl.sim.scan.HAND_SCAN, issue 18).
//
// Why in C++: inductor's C++ wrapper calls an op through the dispatcher in every step of the
// scan's loop, and an op implemented in Python costs the GIL and the interpreter each time
// (several times a kernel's own work at small batches: docs/speed.md, fourteenth session).
// Here a call is a lookup of the kernel and one C call.
//
// Each op takes the kernel's tensors in the kernel's order and the kernel's id: a digest of its
// configuration (rnnctl.sim.handwritten.kernel_id), under which rnnctl_calls_register loaded
// the library built for it (rnnctl.sim.rigid.library, .solve.library, .nest.library; its
// "kernel", by dlopen) with the element count each tensor must have. Every tensor must be a contiguous CPU
// tensor of the first one's dtype, float32 or float64, of its count. An id, not the path and
// the counts themselves: with a string or a list among its arguments, inductor's C++ wrapper
// calls an op through ATen's IValues, whose headers add seconds to every cold compile, and
// with tensors and numbers alone through the C shim. The schemas are defined from Python
// (rnnctl.sim.handwritten), so that dynamo traces the ops before this library is built.
//
// Against torch's stable ABI (torch/csrc/stable; rnnctl asks for torch 2.10 and later), not
// torch/library.h: the build then takes a fraction of the time, and a cold compile builds this
// file on the second core while dynamo traces.
#define TORCH_TARGET_VERSION (((0ULL + 2) << 56) | ((0ULL + 10) << 48))
#include <torch/csrc/stable/library.h>
#include <torch/csrc/stable/tensor.h>

#include <dlfcn.h>

#include <array>
#include <atomic>
#include <cstdint>
#include <cstdio>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

namespace {

using torch::stable::Tensor;
using torch::headeronly::ScalarType;

struct Kernel {
  void* fn;
  std::vector<int64_t> numels;
  std::string path;
};

std::mutex lock;
std::unordered_map<int64_t, Kernel> kernels;  // id -> its library's kernel (rnnctl_calls_register)
std::atomic<long long> counts[3];  // calls of each op (rnnctl_calls_count: what the tests ask)

const char* dtype_name(ScalarType t) {
  return t == ScalarType::Double ? "float64" : t == ScalarType::Float ? "float32" : "a dtype other than float32/64";
}

template <size_t N>
std::array<void*, N> pointers(const char* op, const std::array<const Tensor*, N>& ts, int64_t id, void** fn) {
  const Kernel* k = nullptr;
  {
    std::lock_guard<std::mutex> hold(lock);
    auto found = kernels.find(id);
    if (found != kernels.end()) k = &found->second;  // (entries are never removed: the pointer stays valid)
  }
  STD_TORCH_CHECK(k != nullptr, "rnnctl::", op, ": no kernel ", id,
                  " registered (rnnctl.sim.handwritten.register_kernel names its library first)");
  STD_TORCH_CHECK(k->numels.size() == N, "rnnctl::", op, ": the kernel ", k->path, " takes ", k->numels.size(),
                  " tensors, not ", N);
  const ScalarType dtype = ts[0]->scalar_type();
  STD_TORCH_CHECK(dtype == ScalarType::Double || dtype == ScalarType::Float, "rnnctl::", op,
                  ": float32 or float64 tensors, not ", dtype_name(dtype));
  std::array<void*, N> out;
  for (size_t i = 0; i < N; ++i) {
    const Tensor& t = *ts[i];
    const bool contiguous = t.is_contiguous();
    STD_TORCH_CHECK(t.is_cpu() && contiguous && t.scalar_type() == dtype && t.numel() == k->numels[i], "rnnctl::", op,
                    ": argument ", i, " must be a contiguous CPU tensor of ", k->numels[i], " elements of ",
                    dtype_name(dtype), ", not ", t.numel(), " of ", dtype_name(t.scalar_type()),
                    t.is_cpu() ? " on the CPU" : " off the CPU", " (contiguous: ", contiguous ? "yes" : "no", ")");
    out[i] = t.data_ptr();
  }
  *fn = k->fn;
  return out;
}

void rigid_terms_call(Tensor q, Tensor qd, Tensor scale, Tensor M, Tensor bias, int64_t kernel) {
  void* fn;
  auto p = pointers<5>("rigid_terms_call", {&q, &qd, &scale, &M, &bias}, kernel, &fn);
  counts[0].fetch_add(1, std::memory_order_relaxed);
  reinterpret_cast<void (*)(void*, void*, void*, void*, void*)>(fn)(p[0], p[1], p[2], p[3], p[4]);
}

void spd_solve_call(Tensor M, Tensor rhs, Tensor x, int64_t kernel) {
  void* fn;
  auto p = pointers<3>("spd_solve_call", {&M, &rhs, &x}, kernel, &fn);
  counts[1].fetch_add(1, std::memory_order_relaxed);
  reinterpret_cast<void (*)(void*, void*, void*)>(fn)(p[0], p[1], p[2]);
}

void sensitivity_nest_call(Tensor V, Tensor W, Tensor h, Tensor P1, Tensor P2, Tensor P, Tensor terms, Tensor S,
                           int64_t kernel) {
  void* fn;
  auto p = pointers<8>("sensitivity_nest_call", {&V, &W, &h, &P1, &P2, &P, &terms, &S}, kernel, &fn);
  counts[2].fetch_add(1, std::memory_order_relaxed);
  reinterpret_cast<void (*)(void*, void*, void*, void*, void*, void*, void*, void*)>(fn)(
      p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]);
}

}  // namespace

// Load the library at path (its "kernel") as kernel id, its n tensors of numels[i] elements
// each; 0, or -1 where it cannot be loaded (dlerror's words in err, of err_size bytes), -2
// where id has other counts already.
extern "C" int rnnctl_calls_register(long long id, const char* path, const long long* numels, int n, char* err,
                                     int err_size) {
  std::vector<int64_t> want(numels, numels + n);
  std::lock_guard<std::mutex> hold(lock);
  auto found = kernels.find(id);
  // (an id names a configuration, whose library in another cache directory is the same code)
  if (found != kernels.end()) return found->second.numels == want ? 0 : -2;
  void* handle = dlopen(path, RTLD_NOW | RTLD_LOCAL);
  void* fn = handle != nullptr ? dlsym(handle, "kernel") : nullptr;
  if (fn == nullptr) {
    const char* why = dlerror();
    snprintf(err, err_size, "%s", why != nullptr ? why : "no kernel in it");
    return -1;
  }
  kernels.emplace(id, Kernel{fn, std::move(want), path});
  return 0;
}

// How many times op i (0 rigid_terms_call, 1 spd_solve_call, 2 sensitivity_nest_call) ran in
// this process.
extern "C" long long rnnctl_calls_count(int i) { return (i >= 0 && i < 3) ? counts[i].load() : -1; }

STABLE_TORCH_LIBRARY_IMPL(rnnctl, CPU, m) {
  m.impl("rigid_terms_call", TORCH_BOX(&rigid_terms_call));
  m.impl("spd_solve_call", TORCH_BOX(&spd_solve_call));
  m.impl("sensitivity_nest_call", TORCH_BOX(&sensitivity_nest_call));
}
