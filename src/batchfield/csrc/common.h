// The includes, the instruction-set switches and the per-thread scratch buffers.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <mutex>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__linux__)
#include <unistd.h>
#endif

#if defined(__x86_64__) || defined(_M_X64) || defined(__SSE__)
#include <xmmintrin.h>
#endif

#if defined(__AVX512F__)
#include <immintrin.h>
#define BATCHFIELD_AVX512 1
#else
#define BATCHFIELD_AVX512 0
#endif
#if !BATCHFIELD_AVX512 && defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define BATCHFIELD_AVX2 1
#else
#define BATCHFIELD_AVX2 0
#endif
#define BATCHFIELD_OWN_GEMM (BATCHFIELD_AVX512 || BATCHFIELD_AVX2)

namespace {

using at::Tensor;

std::atomic<bool> g_own_gemm{true};  // float32: the micro-kernel (AVX-512 / AVX2 builds) or at::mm

// ----------------------------------------------------------------------------------------------
// Scratch memory: a few per-thread buffers reused across models and calls (no allocation, no
// page faults in the loop). Slot s of type T grows to the largest size asked for.
template <typename T>
T* scratch(int slot, int64_t count) {
  thread_local std::vector<T> buffers[16];
  auto& v = buffers[slot];
  if (static_cast<int64_t>(v.size()) < count) v.resize(static_cast<size_t>(count));
  return v.data();
}

// the named per-thread scratch buffers (slots of scratch())
enum Scratch : int {
  kWeightsT = 0,    // one model's weights, each transposed to [in_l, out_l]
  kLayerOut = 1,    // inference: one chunk's outputs of the layers that are not returned
  kGrads = 2,       // backward: one chunk's gradients of every layer output
  kPieces = 3,      // the stage: one chunk's input pieces (after piece 0, which is x itself)
  kPieceGrads = 4,  // backward: their gradients (trainable directions)
  kSin = 5,         // the stage: sin of one band of a block of rows, [kBandRows, nd]
  kCos = 6,         // ... and its cos
  kDirsT = 7,       // the stage: f0 D_k^T, [D, nd]
  kPhaseGrad = 8,   // backward: dL/dP0 of one chunk, [n, nd]
  kDirsGradT = 9,   // backward: dL/d(f0 D_k^T) summed over a task's chunks, [D, nd]
  kAdamRoots = 10,  // the optimiser: torch's sqrt of a block of second moments
  kPhase = 11,      // the stage: P0 of a chunk, [n, nd]
  kDamp = 12,       // the damped stage (in double): one band's damping of a block, [kBandRows, nd]
};

}  // namespace
