// A pool of small CPU buffers for torch, installed while a compiled scan runs (rnnctl/sim/pool.py).
//
// Why: at small batches most of a scanned step is not arithmetic but the buffers inductor's
// compiled body allocates and frees in every step (some 50 at B = 1, most of them under a
// kilobyte). torch's CPU allocator takes each from glibc's posix_memalign, whose aligned path
// splits and merges heap chunks on every call. This allocator keeps freed buffers of up to
// kLargest bytes in lists by size class and hands them out again; larger requests, and every
// request while it is not installed, go to the allocator that was there before.
//
// A buffer is one block from posix_memalign: kAlign bytes of header (its size class), then the
// data, aligned as torch's own CPU allocator aligns it (64 bytes). The data pointer is also the
// DataPtr's context (a "simple" DataPtr, as torch's own); the deleter finds the header before it.
#include <c10/core/Allocator.h>
#include <c10/core/CPUAllocator.h>

#include <cstdint>
#include <cstdlib>
#include <mutex>
#include <vector>

namespace {

constexpr std::size_t kAlign = 64;             // bytes: c10's CPU alignment, and the header
constexpr std::size_t kLargest = 1 << 20;      // bytes: the largest request pooled
constexpr std::size_t kClasses = kLargest / kAlign;
constexpr std::size_t kCapBytes = 64u << 20;   // bytes: the most the pool keeps while installed

struct Pool {
  std::mutex mutex;
  std::vector<void*> lists[kClasses + 1];      // free blocks by size class (multiples of kAlign)
  std::size_t cached = 0;                      // bytes in the lists
  bool on = false;                             // installed: freed buffers return to the lists
  c10::Allocator* before = nullptr;            // the allocator it stands in front of
  unsigned long long hits = 0, misses = 0, installs = 0;
};

Pool& pool() {
  static Pool* p = new Pool();  // never destroyed: buffers may be freed during interpreter exit
  return *p;
}

void release(void* data) {
  if (data == nullptr) return;
  char* block = static_cast<char*>(data) - kAlign;
  const std::size_t cls = *reinterpret_cast<std::size_t*>(block);
  Pool& p = pool();
  {
    std::lock_guard<std::mutex> guard(p.mutex);
    if (p.on && p.cached + cls * kAlign <= kCapBytes) {
      p.lists[cls].push_back(block);
      p.cached += cls * kAlign;
      return;
    }
  }
  std::free(block);
}

struct PooledAllocator final : c10::Allocator {
  c10::DataPtr allocate(std::size_t n) override {
    Pool& p = pool();
    if (n == 0 || n > kLargest) return p.before->allocate(n);
    const std::size_t cls = (n + kAlign - 1) / kAlign;
    void* block = nullptr;
    {
      std::lock_guard<std::mutex> guard(p.mutex);
      auto& list = p.lists[cls];
      if (!list.empty()) {
        block = list.back();
        list.pop_back();
        p.cached -= cls * kAlign;
        ++p.hits;
      } else {
        ++p.misses;
      }
    }
    if (block == nullptr) {
      TORCH_CHECK(posix_memalign(&block, kAlign, (cls + 1) * kAlign) == 0,
                  "rnnctl's buffer pool: out of memory allocating ", n, " bytes");
      *static_cast<std::size_t*>(block) = cls;
    }
    void* data = static_cast<char*>(block) + kAlign;
    return {data, data, &release, c10::Device(c10::DeviceType::CPU)};
  }
  c10::DeleterFnPtr raw_deleter() const override { return &release; }
  void copy_data(void* dest, const void* src, std::size_t count) const override {
    default_copy_data(dest, src, count);
  }
};

PooledAllocator pooled;

}  // namespace

extern "C" {

// Put the pool in front of torch's CPU allocator; 0 if it already is.
int rnnctl_pool_install() {
  Pool& p = pool();
  c10::Allocator* now = c10::GetAllocator(c10::DeviceType::CPU);
  if (now == &pooled) return 0;
  {
    std::lock_guard<std::mutex> guard(p.mutex);
    p.before = now;
    p.on = true;
    ++p.installs;
  }
  // c10 lets an allocator be replaced only at a priority at least the current one's.
  c10::SetAllocator(c10::DeviceType::CPU, &pooled, UINT8_MAX);
  return 1;
}

// Give torch its allocator back and free the pooled buffers; buffers still in use are freed
// when their tensors go. 0 if the pool was not installed.
int rnnctl_pool_uninstall() {
  Pool& p = pool();
  if (c10::GetAllocator(c10::DeviceType::CPU) != &pooled) return 0;
  c10::SetAllocator(c10::DeviceType::CPU, p.before, UINT8_MAX);
  std::vector<void*> blocks;
  {
    std::lock_guard<std::mutex> guard(p.mutex);
    p.on = false;
    for (auto& list : p.lists) {
      blocks.insert(blocks.end(), list.begin(), list.end());
      list.clear();
    }
    p.cached = 0;
  }
  for (void* block : blocks) std::free(block);
  return 1;
}

// hits, misses, installs, bytes cached now
void rnnctl_pool_stats(unsigned long long* out) {
  Pool& p = pool();
  std::lock_guard<std::mutex> guard(p.mutex);
  out[0] = p.hits;
  out[1] = p.misses;
  out[2] = p.installs;
  out[3] = p.cached;
}

}  // extern "C"
