// How the work is cut: rows in cache-sized chunks, models and row blocks shared out over the threads, denormals flushed; rows grouped by key.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "common.h"

namespace {


// A task's rows in chunks of at most g_chunk_rows, split evenly (an object's 1200 rows: two of
// 600; a block of the background's 8400: nine of 934), so that each chunk's matrices stay in
// cache and the per-thread scratch stays bounded whatever the number of points. Wide layers take
// fewer rows, so that a layer's input and output matrices of a chunk fit in one core's L2
// together (on a 512 KiB L2, hidden 128 runs in chunks of 512 rows). What each choice gained
// when it was made is in docs/engine.md ("Chunks and task order").
int64_t g_chunk_rows = 1024;

// One core's L2 cache in bytes (Linux: sysconf), 1 MiB where unknown.
int64_t l2_bytes() {
  static const int64_t bytes = [] {
#if defined(__linux__) && defined(_SC_LEVEL2_CACHE_SIZE)
    const long v = sysconf(_SC_LEVEL2_CACHE_SIZE);
    if (v > 0) return static_cast<int64_t>(v);
#endif
    return int64_t(1) << 20;
  }();
  return bytes;
}

// The chunk height for a program: g_chunk_rows, or fewer (not below 64) where two [rows, width]
// matrices of its widest layer would not fit in L2.
int64_t chunk_rows_for(const std::vector<int64_t>& in_total, const std::vector<int64_t>& out_width,
                       int64_t element) {
  TORCH_CHECK(element > 0, "chunk_rows: element_size must be positive, got ", element);
  TORCH_CHECK(in_total.size() == out_width.size(), "chunk_rows: one input and one output width "
              "per layer, got ", in_total.size(), " and ", out_width.size());
  int64_t width = 1;
  for (size_t l = 0; l < in_total.size(); ++l)
    width = std::max({width, in_total[l], out_width[l]});
  const int64_t fit = l2_bytes() / (2 * width * element);
  return std::min(g_chunk_rows, std::max<int64_t>(64, fit));
}

template <typename F>
void for_each_chunk(int64_t n, int64_t cap, const F& body) {
  const int64_t chunks = std::max<int64_t>(1, (n + cap - 1) / cap);
  const int64_t rows = (n + chunks - 1) / chunks;
  for (int64_t c0 = 0; c0 < n; c0 += rows) body(c0, std::min(rows, n - c0));
}

// How many row blocks each model's N points are cut into: one when there are at least as many
// models as threads; otherwise enough blocks to give every thread work (at least 256 rows each).
int64_t row_blocks(int64_t K, int64_t N) {
  const int64_t threads = at::get_num_threads();
  if (K >= threads) return 1;
  const int64_t want = (threads + K - 1) / K;
  return std::max<int64_t>(1, std::min<int64_t>(want, N / 256));
}

// Denormals flushed to zero (FTZ) and read as zero (DAZ) on this thread while in scope, the
// previous mode restored after. Training drives many gradients toward zero; once products meet
// denormal operands (|x| < 1.2e-38 in float32) every instruction on them takes a slow microcode
// path — a shape-field fit spent 26 s instead of 16 s in the same steps. Only the engine's layers
// run this way; the optimiser's passes keep torch's IEEE arithmetic (bit-identical updates).
struct FlushDenormals {
#if defined(__x86_64__) || defined(_M_X64) || defined(__SSE__)
  unsigned int saved = _mm_getcsr();
  FlushDenormals() { _mm_setcsr(saved | 0x8040u); }  // FTZ (bit 15) | DAZ (bit 6)
  ~FlushDenormals() { _mm_setcsr(saved); }
#endif
};

// Run body(k, block, n0, n, k_next) over every model k and row block [n0, n0 + n) of its
// rows_of(k) points on the intra-op threads, handing tasks out one at a time, so a thread slowed
// down (a busy core) takes fewer of them instead of holding up the others. Each thread takes its
// next task before it runs the current one and passes that task's model as k_next (-1 at the
// end): the body may prefetch its weights — with tens of points per model (packed evaluation)
// the first reads of each model's weights from memory were a large share of its time. The
// backward hands tasks out last first (`reverse`): the outputs the forward wrote last are the
// likeliest still in cache (measured in docs/engine.md, "Chunks and task order").
template <typename F, typename R>
void for_each_task(int64_t K, const R& rows_of, int64_t blocks, const F& body,
                   bool reverse = false) {
  const int64_t count = K * blocks;
  const auto model_of = [&](int64_t t) {
    if (t >= count) return int64_t(-1);
    return (reverse ? count - 1 - t : t) / blocks;
  };
  auto run = [&](int64_t t, int64_t t_next) {
    if (reverse) t = count - 1 - t;
    const int64_t k = t / blocks, block = t % blocks;
    const int64_t N = rows_of(k), rows = (N + blocks - 1) / blocks, n0 = block * rows;
    // every task runs, an empty one (a model with fewer rows than blocks, or none) with n = 0:
    // the backward must still clear its share of the weight gradients
    body(k, block, std::min(n0, N), std::max<int64_t>(0, std::min(rows, N - n0)),
         model_of(t_next));
  };
  const int64_t tasks = std::min<int64_t>(count, at::get_num_threads());
  if (tasks <= 1) {
    at::AutoDispatchBelowADInplaceOrView guard;
    FlushDenormals ftz;
    for (int64_t t = 0; t < count; ++t) run(t, t + 1);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
    // worker threads do not inherit the caller's autograd state: skip autograd dispatch here
    at::AutoDispatchBelowADInplaceOrView guard;
    FlushDenormals ftz;
    for (int64_t t = next.fetch_add(1); t < count;) {
      const int64_t t_next = next.fetch_add(1);
      run(t, t_next);
      t = t_next;
    }
  });
}

// Ask for n elements from p into cache (for reading, or for writing), one request per line.
template <typename T>
inline void prefetch(const T* p, int64_t n, bool write = false) {
  const char* c = reinterpret_cast<const char*>(p);
  const int64_t bytes = n * static_cast<int64_t>(sizeof(T));
  if (write) {
    for (int64_t b = 0; b < bytes; b += 64) __builtin_prefetch(c + b, 1, 2);
  } else {
    for (int64_t b = 0; b < bytes; b += 64) __builtin_prefetch(c + b, 0, 2);
  }
}

// Rows grouped by an integer key, stably: order[j] = the row that lands at position j when rows
// are sorted by key (ties in row order), and inverse[i] = where row i landed (order[inverse[i]] =
// i). One counting pass and one placing pass, O(rows + keys) — a comparison sort of 10^4 slot ids
// cost more than a whole step's Python (packed evaluation groups a batch's points by model).
std::vector<Tensor> group_rows(const Tensor& keys, int64_t n_keys) {
  TORCH_CHECK(keys.dim() == 1 && keys.scalar_type() == at::kLong && keys.is_cpu(),
              "group_rows: keys must be a 1-D int64 CPU tensor, got ", keys.sizes(), " ",
              keys.scalar_type());
  TORCH_CHECK(n_keys >= 0, "group_rows: n_keys must be >= 0, got ", n_keys);
  const Tensor k = keys.contiguous();
  const int64_t n = k.numel();
  const int64_t* key = k.data_ptr<int64_t>();
  std::vector<int64_t> next(static_cast<size_t>(n_keys) + 1, 0);
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(key[i] >= 0 && key[i] < n_keys, "group_rows: keys[", i, "] = ", key[i],
                " is outside [0, ", n_keys, ")");
    ++next[key[i] + 1];
  }
  for (int64_t j = 0; j < n_keys; ++j) next[j + 1] += next[j];
  Tensor order = at::empty({n}, k.options()), inverse = at::empty({n}, k.options());
  int64_t* o = order.data_ptr<int64_t>();
  int64_t* inv = inverse.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i) {
    const int64_t at = next[key[i]]++;
    inv[i] = at;
    o[at] = i;
  }
  return {order, inverse};
}

}  // namespace
