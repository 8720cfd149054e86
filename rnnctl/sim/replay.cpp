// The loop of rnnctl.sim.replay: inductor's C++ kernels of one iteration of the scan's body,
// called once per iteration from fixed buffers (the pointer table), with each iteration's
// recorded signals copied out. No torch headers: the kernels take plain pointers.
#include <array>
#include <cstdint>
#include <cstring>
#include <utility>

namespace {

constexpr std::size_t MAX_ARGS = 192;  // a kernel with more arguments gets a library of its own (RNNCTL_WIDE_ARITY)
using Trampoline = void (*)(void*, void* const*);

template <std::size_t>
using Ptr = void*;

// Every argument of an inductor CPU kernel is a pointer (a buffer); on the platforms torch
// builds for, pointers of any type are passed alike, so a kernel is called as f(void*, ...).
template <std::size_t... I>
void call_with(void* f, void* const* a, std::index_sequence<I...>) {
  reinterpret_cast<void (*)(Ptr<I>...)>(f)(a[I]...);
}

template <std::size_t N>
void trampoline(void* f, void* const* a) {
  call_with(f, a, std::make_index_sequence<N>{});
}

template <std::size_t... N>
constexpr std::array<Trampoline, sizeof...(N)> make_table(std::index_sequence<N...>) {
  return {&trampoline<N>...};
}

}  // namespace

#ifdef RNNCTL_WIDE_ARITY
// Built once for a kernel with more than MAX_ARGS arguments (the Panda's step has 475), with
// -DRNNCTL_WIDE_ARITY=n: the trampoline of that arity alone (every arity up to n in one
// library would take GCC a time that grows as n squared: about 19 s for 512).
extern "C" void rnnctl_replay_wide(void* f, void* const* a) {
  call_with(f, a, std::make_index_sequence<RNNCTL_WIDE_ARITY>{});
}
#else
namespace {
const std::array<Trampoline, MAX_ARGS + 1> TABLE = make_table(std::make_index_sequence<MAX_ARGS + 1>{});
}  // namespace

extern "C" int64_t rnnctl_replay_max_args() { return static_cast<int64_t>(MAX_ARGS); }

// The trampoline that calls a kernel of n arguments (n <= MAX_ARGS), as a pointer for tramps.
extern "C" void* rnnctl_replay_trampoline(int64_t n) {
  return reinterpret_cast<void*>(TABLE[static_cast<std::size_t>(n)]);
}

// fns[j], tramps[j], arity[j]: the kernels in their order of call, each with the trampoline of
// its arity (rnnctl_replay_trampoline, or a wide library's rnnctl_replay_wide). table:
// iterations rows of per_iter pointers: each kernel's arguments in turn, then the n_copy
// signal sources; iteration i copies nbytes[c] from its source c to dst[c] + i * nbytes[c].
extern "C" void rnnctl_replay_run(void* const* fns, void* const* tramps, const int64_t* arity, int64_t n_fns,
                                  void* const* table, int64_t iterations, int64_t per_iter, int64_t n_copy,
                                  const int64_t* nbytes, char* const* dst) {
  for (int64_t i = 0; i < iterations; ++i) {
    void* const* a = table + i * per_iter;
    for (int64_t j = 0; j < n_fns; ++j) {
      reinterpret_cast<Trampoline>(tramps[j])(fns[j], a);
      a += arity[j];
    }
    for (int64_t c = 0; c < n_copy; ++c) std::memcpy(dst[c] + i * nbytes[c], a[c], static_cast<std::size_t>(nbytes[c]));
  }
}
#endif
