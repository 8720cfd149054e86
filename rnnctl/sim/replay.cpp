// The loop of rnnctl.sim.replay: inductor's C++ kernels of one iteration of the scan's body,
// called once per iteration from fixed buffers (the pointer table), with each iteration's
// recorded signals copied out. No torch headers: the kernels take plain pointers.
#include <array>
#include <cstdint>
#include <cstring>
#include <utility>

namespace {

constexpr std::size_t MAX_ARGS = 192;  // kernels with more arguments are refused (replay.py)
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

const std::array<Trampoline, MAX_ARGS + 1> TABLE = make_table(std::make_index_sequence<MAX_ARGS + 1>{});

}  // namespace

extern "C" int64_t rnnctl_replay_max_args() { return static_cast<int64_t>(MAX_ARGS); }

// fns[j], arity[j]: the kernels in their order of call. table: iterations rows of per_iter
// pointers: each kernel's arguments in turn, then the n_copy signal sources; iteration i copies
// nbytes[c] from its source c to dst[c] + i * nbytes[c].
extern "C" void rnnctl_replay_run(void* const* fns, const int64_t* arity, int64_t n_fns, void* const* table,
                                  int64_t iterations, int64_t per_iter, int64_t n_copy, const int64_t* nbytes,
                                  char* const* dst) {
  for (int64_t i = 0; i < iterations; ++i) {
    void* const* a = table + i * per_iter;
    for (int64_t j = 0; j < n_fns; ++j) {
      TABLE[static_cast<std::size_t>(arity[j])](fns[j], a);
      a += arity[j];
    }
    for (int64_t c = 0; c < n_copy; ++c) std::memcpy(dst[c] + i * nbytes[c], a[c], static_cast<std::size_t>(nbytes[c]));
  }
}
