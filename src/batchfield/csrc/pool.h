// The pool of reused output buffers.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "common.h"

namespace {

// Output buffers reused across calls: a forward's layer outputs live until the backward is done
// with them, so each call would otherwise allocate tens of MB of fresh pages — and page-fault on
// every one of them (glibc hands large blocks back to the kernel). A buffer is reused only when
// nothing but this pool holds it any more (no tensor, view or autograd node refers to it).
std::mutex g_pool_mutex;
std::vector<Tensor> g_pool;
constexpr size_t kPoolMax = 512;

Tensor pooled_empty(at::IntArrayRef shape, const at::TensorOptions& opts) {
  std::lock_guard<std::mutex> lock(g_pool_mutex);
  int64_t numel = 1;
  for (int64_t d : shape) numel *= d;
  // the pool's own tensors are never handed out (a Python object would keep them alive), only
  // new tensors on their storage — not views, so autograd treats them as ordinary outputs (they
  // may be modified in place) — and "free" is "no other tensor on its storage left"
  auto on = [&](const Tensor& t) {
    Tensor out = at::empty({0}, opts);
    out.set_(t.storage(), 0, shape);
    return out;
  };
  // the free buffer of this size taken last (it is the warmest in cache, and a steady loop gets
  // the same buffer on every call); taken buffers move to the back, so the front holds those
  // unused longest: a full pool gives up its oldest free buffer for a new shape — a process that
  // has run many shapes before (a test suite, a sweep) still reuses the buffers of its current
  // shapes instead of allocating fresh ones on every call
  const auto dtype = opts.dtype().toScalarType();
  for (size_t i = g_pool.size(); i-- > 0;) {
    Tensor& t = g_pool[i];
    if (t.storage().use_count() == 1 && t.numel() == numel && t.scalar_type() == dtype) {
      Tensor taken = std::move(t);
      g_pool.erase(g_pool.begin() + static_cast<std::ptrdiff_t>(i));
      g_pool.push_back(std::move(taken));
      return on(g_pool.back());
    }
  }
  Tensor t = at::empty({numel}, opts);
  if (g_pool.size() >= kPoolMax) {
    size_t oldest_free = 0;
    while (oldest_free < g_pool.size() && g_pool[oldest_free].storage().use_count() != 1) {
      ++oldest_free;
    }
    if (oldest_free == g_pool.size()) return on(t);  // every pooled buffer is in use
    g_pool.erase(g_pool.begin() + static_cast<std::ptrdiff_t>(oldest_free));
  }
  g_pool.push_back(t);
  return on(t);
}

// (entries, entries that nothing else refers to, bytes held) of the output pool
std::vector<int64_t> pool_info() {
  std::lock_guard<std::mutex> lock(g_pool_mutex);
  int64_t free_entries = 0, bytes = 0;
  for (const Tensor& t : g_pool) {
    free_entries += t.storage().use_count() == 1;
    bytes += static_cast<int64_t>(t.storage().nbytes());
  }
  return {static_cast<int64_t>(g_pool.size()), free_entries, bytes};
}

// whether a tensor's storage is one of the pool's buffers
bool in_pool(const Tensor& x) {
  std::lock_guard<std::mutex> lock(g_pool_mutex);
  for (const Tensor& t : g_pool) {
    if (t.storage().is_alias_of(x.storage())) return true;
  }
  return false;
}

// frees every pooled buffer that nothing refers to; returns the bytes given back
int64_t release_pool() {
  std::lock_guard<std::mutex> lock(g_pool_mutex);
  int64_t bytes = 0;
  std::vector<Tensor> kept;
  for (Tensor& t : g_pool) {
    if (t.storage().use_count() == 1) {
      bytes += static_cast<int64_t>(t.storage().nbytes());
    } else {
      kept.push_back(std::move(t));
    }
  }
  g_pool = std::move(kept);
  return bytes;
}


}  // namespace
