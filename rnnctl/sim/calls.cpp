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
// The scan's AOTInductor packages (rnnctl.sim.package) call the same ops without the dispatcher,
// through their C shim forms at the end of this file (aoti_torch_cpu_<op>).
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
#include <utility>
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

// What a call checks and passes of a tensor, from the dispatcher's (stable) Tensor or from the
// handle AOTInductor's packages pass (the aoti_torch_cpu_* entry points below).
struct View {
  int dtype;  // 0 float64, 1 float32, -1 another
  bool cpu, contiguous;
  int64_t numel;
  void* data;
};

View view(const Tensor& t) {
  const ScalarType s = t.scalar_type();
  return {s == ScalarType::Double ? 0 : s == ScalarType::Float ? 1 : -1, t.is_cpu(), t.is_contiguous(), t.numel(),
          t.data_ptr()};
}

View view(AtenTensorHandle h) {
  int32_t dtype = 0, device = 0;
  bool contiguous = false;
  int64_t numel = 0;
  void* data = nullptr;
  STD_TORCH_CHECK(aoti_torch_get_dtype(h, &dtype) == AOTI_TORCH_SUCCESS &&
                      aoti_torch_get_device_type(h, &device) == AOTI_TORCH_SUCCESS &&
                      aoti_torch_is_contiguous(h, &contiguous) == AOTI_TORCH_SUCCESS &&
                      aoti_torch_get_numel(h, &numel) == AOTI_TORCH_SUCCESS &&
                      aoti_torch_get_data_ptr(h, &data) == AOTI_TORCH_SUCCESS,
                  "rnnctl: a tensor handle AOTInductor passed cannot be read");
  return {dtype == aoti_torch_dtype_float64() ? 0 : dtype == aoti_torch_dtype_float32() ? 1 : -1,
          device == aoti_torch_device_type_cpu(), contiguous, numel, data};
}

const char* dtype_name(int dtype) {
  return dtype == 0 ? "float64" : dtype == 1 ? "float32" : "a dtype other than float32/64";
}

const char* const NAMES[3] = {"rigid_terms_call", "spd_solve_call", "sensitivity_nest_call"};

template <size_t... I>
void invoke(void* fn, const std::array<void*, sizeof...(I)>& p, std::index_sequence<I...>) {
  using Fn = void (*)(decltype((void)I, static_cast<void*>(nullptr))...);  // (N pointers, in order)
  reinterpret_cast<Fn>(fn)(p[I]...);
}

// Op ``op`` (an index of NAMES) on tensors ``ts``, the kernel registered as ``id``: checks each
// tensor against the registration, then calls the kernel. Throws (STD_TORCH_CHECK) on a mismatch,
// before the kernel touches memory.
template <size_t N>
void call(int op, const std::array<View, N>& ts, int64_t id) {
  const char* name = NAMES[op];
  const Kernel* k = nullptr;
  {
    std::lock_guard<std::mutex> hold(lock);
    auto found = kernels.find(id);
    if (found != kernels.end()) k = &found->second;  // (entries are never removed: the pointer stays valid)
  }
  STD_TORCH_CHECK(k != nullptr, "rnnctl::", name, ": no kernel ", id,
                  " registered (rnnctl.sim.handwritten.register_kernel names its library first)");
  STD_TORCH_CHECK(k->numels.size() == N, "rnnctl::", name, ": the kernel ", k->path, " takes ", k->numels.size(),
                  " tensors, not ", N);
  const int dtype = ts[0].dtype;
  STD_TORCH_CHECK(dtype >= 0, "rnnctl::", name, ": float32 or float64 tensors, not ", dtype_name(dtype));
  std::array<void*, N> p;
  for (size_t i = 0; i < N; ++i) {
    const View& t = ts[i];
    STD_TORCH_CHECK(t.cpu && t.contiguous && t.dtype == dtype && t.numel == k->numels[i], "rnnctl::", name,
                    ": argument ", i, " must be a contiguous CPU tensor of ", k->numels[i], " elements of ",
                    dtype_name(dtype), ", not ", t.numel, " of ", dtype_name(t.dtype),
                    t.cpu ? " on the CPU" : " off the CPU", " (contiguous: ", t.contiguous ? "yes" : "no", ")");
    p[i] = t.data;
  }
  counts[op].fetch_add(1, std::memory_order_relaxed);
  invoke(k->fn, p, std::make_index_sequence<N>{});
}

void rigid_terms_call(Tensor q, Tensor qd, Tensor scale, Tensor M, Tensor bias, int64_t kernel) {
  call<5>(0, {view(q), view(qd), view(scale), view(M), view(bias)}, kernel);
}

void spd_solve_call(Tensor M, Tensor rhs, Tensor x, int64_t kernel) {
  call<3>(1, {view(M), view(rhs), view(x)}, kernel);
}

void sensitivity_nest_call(Tensor V, Tensor W, Tensor h, Tensor P1, Tensor P2, Tensor P, Tensor terms, Tensor S,
                           int64_t kernel) {
  call<8>(2, {view(V), view(W), view(h), view(P1), view(P2), view(P), view(terms), view(S)}, kernel);
}

thread_local std::string last_error;  // (rnnctl_calls_last_error)

// The C shim form of an op, as an AOTInductor package calls it (no dispatcher there): the
// error as a code, its words kept for rnnctl_calls_last_error.
template <size_t N>
AOTITorchError shim(int op, const std::array<AtenTensorHandle, N>& hs, int64_t id) {
  if (!last_error.empty()) last_error.clear();  // (the words are of this call's failure only)
  try {
    std::array<View, N> ts;
    for (size_t i = 0; i < N; ++i) ts[i] = view(hs[i]);
    call<N>(op, ts, id);
    return AOTI_TORCH_SUCCESS;
  } catch (const std::exception& e) {
    last_error = e.what();
    return AOTI_TORCH_FAILURE;
  }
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

// The ops as AOTInductor's packages call them (rnnctl.sim.handwritten.AOTI_SHIMS, which
// declares them to inductor: its aot_inductor.custom_ops_to_c_shims): aoti_torch_cpu_<op>, the
// op's tensors as borrowed handles, its int, and a pointer for a result the ops do not have
// (inductor passes nullptr). A package's .so leaves these names to the dynamic linker: this
// library must be loaded with RTLD_GLOBAL first (rnnctl.sim.handwritten.calls_global).
extern "C" AOTITorchError aoti_torch_cpu_rigid_terms_call(AtenTensorHandle q, AtenTensorHandle qd,
                                                          AtenTensorHandle scale, AtenTensorHandle M,
                                                          AtenTensorHandle bias, int64_t kernel, AtenTensorHandle*) {
  return shim<5>(0, {q, qd, scale, M, bias}, kernel);
}

extern "C" AOTITorchError aoti_torch_cpu_spd_solve_call(AtenTensorHandle M, AtenTensorHandle rhs, AtenTensorHandle x,
                                                        int64_t kernel, AtenTensorHandle*) {
  return shim<3>(1, {M, rhs, x}, kernel);
}

extern "C" AOTITorchError aoti_torch_cpu_sensitivity_nest_call(AtenTensorHandle V, AtenTensorHandle W,
                                                               AtenTensorHandle h, AtenTensorHandle P1,
                                                               AtenTensorHandle P2, AtenTensorHandle P,
                                                               AtenTensorHandle terms, AtenTensorHandle S,
                                                               int64_t kernel, AtenTensorHandle*) {
  return shim<8>(2, {V, W, h, P1, P2, P, terms, S}, kernel);
}

// The words of the last failed aoti_torch_cpu_* call on this thread ("" where none failed).
extern "C" const char* rnnctl_calls_last_error() { return last_error.c_str(); }

// How many times op i (0 rigid_terms_call, 1 spd_solve_call, 2 sensitivity_nest_call) ran in
// this process.
extern "C" long long rnnctl_calls_count(int i) { return (i >= 0 && i < 3) ? counts[i].load() : -1; }

STABLE_TORCH_LIBRARY_IMPL(rnnctl, CPU, m) {
  m.impl("rigid_terms_call", TORCH_BOX(&rigid_terms_call));
  m.impl("spd_solve_call", TORCH_BOX(&spd_solve_call));
  m.impl("sensitivity_nest_call", TORCH_BOX(&sensitivity_nest_call));
}
