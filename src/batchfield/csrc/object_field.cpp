// Fused CPU forward and backward of batchfield's occupancy-colour field, one model per task.
//
// The network is IcosahedralEncoding followed by OccupancyColourMLP (vMAP's object model):
//   P0 = f0 x D^T                        [N, nd]      (D the model's nd = 21 directions)
//   S_l = sin(2^l P0), l = 0 .. F-1      trunk bands l < T, colour bands l >= T
//   E = [x, S_0 .. S_{T-1}]              [N, 3 + nd T], the trunk input
//   h_0 = relu(E W_0^T + b_0), h_i = relu(h_{i-1} W_i^T (+ E W_i'^T on skip layers) + b_i)
//   logit = h W_head^T + b_head,  c = relu([h, S_T .. S_{F-1}] W_c^T + b_c),
//   rgb = sigmoid(c W_o^T + b_o).
//
// The batched autograd path evaluates each layer for all K models at once, so every operation
// streams [K, N, width] tensors through memory and runs the per-model products through batched
// GEMM. Here the K models are shared out over the threads instead: each model's whole forward
// (or backward) runs on one thread on its own [N, width] matrices, which stay in that core's
// cache, with no autograd graph:
//  * every matrix is point-major ([N, width], rows contiguous), and every product is written so
//    that its output and its right operand are contiguous along the output's columns; then one
//    register-tiled micro-kernel (AVX-512, float32) serves all of them with no packing of the
//    operands — at these sizes BLAS spends a third of its time packing;
//  * bias and ReLU are applied in the micro-kernel's store; the occupancy head, the colour output
//    and its sigmoid backward, and the ReLU backward are single passes over rows in cache;
//  * the encoding's higher bands come from the double-angle recursion (sin 2a = 2 sin a cos a,
//    cos 2a = (cos a - sin a)(cos a + sin a)), which also gives the backward its cosines; the
//    backward recomputes the encoding instead of reading it back from memory.
// Without AVX-512, and in float64, the same code runs its products through at::mm.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <mutex>
#include <type_traits>
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#define BATCHFIELD_AVX512 1
#else
#define BATCHFIELD_AVX512 0
#endif

namespace {

using at::Tensor;

std::atomic<bool> g_own_gemm{true};  // float32: the micro-kernel (AVX-512 builds) or at::mm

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

// ----------------------------------------------------------------------------------------------
// The product every layer is made of:
//   C[m, w] = (accumulate ? C[m, w] : 0) + sum_k A[m * sam + k * sak] * B[k * ldb + w]
// for m < M, w < W, then optionally + bias[w] and ReLU. C and B are contiguous along w; A is
// read one element at a time (broadcast), so any strides do, which lets A be a transposed view.
#if BATCHFIELD_AVX512
// The first `count` of 16 lanes (all 16 when count >= 16).
inline __mmask16 lanes(int64_t count) {
  return count >= 16 ? __mmask16(0xFFFF) : __mmask16((1u << count) - 1u);
}

// One tile: MR rows of C by NV vectors of 16 columns (the last one masked), kept in registers
// over the whole k loop.
template <int MR, int NV>
inline void tile_f32(int64_t K, const float* A, int64_t sam, int64_t sak, const float* B,
                     int64_t ldb, float* C, int64_t ldc, bool accumulate, __mmask16 last,
                     const float* bias, bool relu) {
  __m512 acc[MR][NV];
#pragma GCC unroll 16
  for (int r = 0; r < MR; ++r) {
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) {
      const __mmask16 m = v == NV - 1 ? last : __mmask16(0xFFFF);
      acc[r][v] = accumulate ? _mm512_maskz_loadu_ps(m, C + r * ldc + 16 * v) : _mm512_setzero_ps();
    }
  }
  for (int64_t k = 0; k < K; ++k) {
    __m512 b[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) {
      const __mmask16 m = v == NV - 1 ? last : __mmask16(0xFFFF);
      b[v] = _mm512_maskz_loadu_ps(m, B + k * ldb + 16 * v);
    }
    const float* a = A + k * sak;
#pragma GCC unroll 16
    for (int r = 0; r < MR; ++r) {
      const __m512 ar = _mm512_set1_ps(a[r * sam]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(ar, b[v], acc[r][v]);
    }
  }
#pragma GCC unroll 4
  for (int v = 0; v < NV; ++v) {
    const __mmask16 m = v == NV - 1 ? last : __mmask16(0xFFFF);
    const __m512 bv = bias ? _mm512_maskz_loadu_ps(m, bias + 16 * v) : _mm512_setzero_ps();
#pragma GCC unroll 16
    for (int r = 0; r < MR; ++r) {
      __m512 o = bias ? _mm512_add_ps(acc[r][v], bv) : acc[r][v];
      if (relu) o = _mm512_max_ps(o, _mm512_setzero_ps());
      _mm512_mask_storeu_ps(C + r * ldc + 16 * v, m, o);
    }
  }
}

// All rows for one block of up to 16 * NV columns: tiles of MAXR rows, then one of the remainder.
template <int NV>
void rows_f32(int64_t M, int64_t K, const float* A, int64_t sam, int64_t sak, const float* B,
              int64_t ldb, float* C, int64_t ldc, bool accumulate, __mmask16 last,
              const float* bias, bool relu) {
  constexpr int MAXR = NV == 1 ? 24 : NV == 2 ? 12 : 8;  // accumulators within 32 registers
  int64_t m = 0;
  for (; m + MAXR <= M; m += MAXR)
    tile_f32<MAXR, NV>(K, A + m * sam, sam, sak, B, ldb, C + m * ldc, ldc, accumulate, last, bias,
                       relu);
  const int64_t rest = M - m;
  if (rest == 0) return;
  A += m * sam;
  C += m * ldc;
  switch (rest) {
#define BATCHFIELD_TILE(R)                                                                   \
  case R:                                                                                    \
    if constexpr (R < MAXR)                                                                  \
      tile_f32<R, NV>(K, A, sam, sak, B, ldb, C, ldc, accumulate, last, bias, relu);         \
    break;
    BATCHFIELD_TILE(1) BATCHFIELD_TILE(2) BATCHFIELD_TILE(3) BATCHFIELD_TILE(4)
    BATCHFIELD_TILE(5) BATCHFIELD_TILE(6) BATCHFIELD_TILE(7) BATCHFIELD_TILE(8)
    BATCHFIELD_TILE(9) BATCHFIELD_TILE(10) BATCHFIELD_TILE(11) BATCHFIELD_TILE(12)
    BATCHFIELD_TILE(13) BATCHFIELD_TILE(14) BATCHFIELD_TILE(15) BATCHFIELD_TILE(16)
    BATCHFIELD_TILE(17) BATCHFIELD_TILE(18) BATCHFIELD_TILE(19) BATCHFIELD_TILE(20)
    BATCHFIELD_TILE(21) BATCHFIELD_TILE(22) BATCHFIELD_TILE(23)
#undef BATCHFIELD_TILE
    default:
      break;
  }
}

void gemm_f32(int64_t M, int64_t W, int64_t K, const float* A, int64_t sam, int64_t sak,
              const float* B, int64_t ldb, float* C, int64_t ldc, bool accumulate,
              const float* bias, bool relu) {
  // column blocks of 3 vectors (48 columns) or 2, the last one masked: W = 87 runs as 48 + 39,
  // W = 42 as one block, so each block's pass over A does as much work as it can
  int64_t starts[64], widths[64], nvs[64], blocks = 0;
  for (int64_t w0 = 0, vectors = (W + 15) / 16; vectors > 0 && blocks < 64; ++blocks) {
    const int64_t nv = vectors == 4 ? 2 : std::min<int64_t>(3, vectors);
    starts[blocks] = w0;
    widths[blocks] = std::min<int64_t>(16 * nv, W - w0);
    nvs[blocks] = nv;
    w0 += widths[blocks];
    vectors -= nv;
  }
  TORCH_CHECK(starts[blocks - 1] + widths[blocks - 1] == W, "gemm: too wide (", W, " columns)");
  // panels of 24 rows (a multiple of every tile height): a panel's rows of A stay in cache while
  // every column block passes over them, and B, read once per panel, stays in L2
  constexpr int64_t PANEL = 24;
  for (int64_t m0 = 0; m0 < M; m0 += PANEL) {
    const int64_t rows = std::min(PANEL, M - m0);
    const float* Am = A + m0 * sam;
    float* Cm = C + m0 * ldc;
    for (int64_t q = 0; q < blocks; ++q) {
      const int64_t w0 = starts[q];
      const __mmask16 last = lanes(widths[q] - 16 * (nvs[q] - 1));
      const float* bw = bias ? bias + w0 : nullptr;
      if (nvs[q] == 3) {
        rows_f32<3>(rows, K, Am, sam, sak, B + w0, ldb, Cm + w0, ldc, accumulate, last, bw, relu);
      } else if (nvs[q] == 2) {
        rows_f32<2>(rows, K, Am, sam, sak, B + w0, ldb, Cm + w0, ldc, accumulate, last, bw, relu);
      } else {
        rows_f32<1>(rows, K, Am, sam, sak, B + w0, ldb, Cm + w0, ldc, accumulate, last, bw, relu);
      }
    }
  }
}
#endif

template <typename T>
void gemm(int64_t M, int64_t W, int64_t K, const T* A, int64_t sam, int64_t sak, const T* B,
          int64_t ldb, T* C, int64_t ldc, bool accumulate, const T* bias = nullptr,
          bool relu = false) {
  if (M == 0 || W == 0) return;
#if BATCHFIELD_AVX512
  if constexpr (std::is_same_v<T, float>) {
    if (g_own_gemm.load(std::memory_order_relaxed)) {
      gemm_f32(M, W, K, A, sam, sak, B, ldb, C, ldc, accumulate, bias, relu);
      return;
    }
  }
#endif
  const auto opts = at::TensorOptions().dtype(c10::CppTypeToScalarType<T>::value);
  Tensor a = at::from_blob(const_cast<T*>(A), {M, K}, {sam, sak}, opts);
  Tensor b = at::from_blob(const_cast<T*>(B), {K, W}, {ldb, 1}, opts);
  Tensor c = at::from_blob(C, {M, W}, {ldc, 1}, opts);
  if (accumulate) {
    c.addmm_(a, b);
  } else {
    at::mm_out(c, a, b);
  }
  if (bias || relu) {
    for (int64_t m = 0; m < M; ++m) {
      T* row = C + m * ldc;
      for (int64_t w = 0; w < W; ++w) {
        T v = bias ? row[w] + bias[w] : row[w];
        row[w] = relu && !(v > T(0)) ? T(0) : v;
      }
    }
  }
}

// dst[0, count) = src[0, count), for results that are read again only much later (the saved
// activations): with AVX-512 the stores stream past the cache, so they neither read the
// destination lines from memory first nor evict the working set.
template <typename T>
void save_copy(T* dst, const T* src, int64_t count) {
#if BATCHFIELD_AVX512
  if constexpr (std::is_same_v<T, float>) {
    int64_t i = 0;
    for (; i < count && (reinterpret_cast<uintptr_t>(dst + i) & 63) != 0; ++i) dst[i] = src[i];
    for (; i + 16 <= count; i += 16) _mm512_stream_ps(dst + i, _mm512_loadu_ps(src + i));
    for (; i < count; ++i) dst[i] = src[i];
    return;
  }
#endif
  std::memcpy(dst, src, sizeof(T) * count);
}

// dst[c * rows + r] = scale * src[r * ld + c]: a matrix [rows, cols] (row stride ld) transposed.
template <typename T>
void transpose(const T* src, int64_t rows, int64_t cols, int64_t ld, T* dst, T scale = T(1)) {
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t c = 0; c < cols; ++c) dst[c * rows + r] = scale * src[r * ld + c];
}

// ----------------------------------------------------------------------------------------------
// sin and cos of n values. float32: Cody-Waite reduction by pi/2 and minimax polynomials on
// [-pi/4, pi/4] (error ~1 ulp; the loop vectorises). float64: the library's.
template <typename T>
void sincos(T* s, T* c, int64_t n) {
  const auto opts = at::TensorOptions().dtype(c10::CppTypeToScalarType<T>::value);
  Tensor x = at::from_blob(s, {n}, opts), cx = at::from_blob(c, {n}, opts);
  at::cos_out(cx, x);
  at::sin_out(x, x);
}

template <>
void sincos<float>(float* __restrict s, float* __restrict c, int64_t n) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    const float v = s[i];
    const float q = std::nearbyint(v * 0.636619772367581343f);  // 2 / pi
    float r = v - q * 1.5703125f;  // pi / 2 in three parts, the first two exact in q * part
    r -= q * 4.837512969970703125e-4f;
    r -= q * 7.549789954891882e-8f;
    const int qi = static_cast<int>(q);
    const float r2 = r * r;
    const float sp =
        r + r * r2 * (-1.6666654611e-1f + r2 * (8.3321608736e-3f + r2 * -1.9515295891e-4f));
    const float cp =
        1.0f - 0.5f * r2 +
        r2 * r2 *
            (4.166664568298827e-2f + r2 * (-1.388731625493765e-3f + r2 * 2.443315711809948e-5f));
    float sv = (qi & 1) ? cp : sp;
    float cv = (qi & 1) ? sp : cp;
    sv = (qi & 2) ? -sv : sv;
    cv = ((qi + 1) & 2) ? -cv : cv;
    s[i] = sv;
    c[i] = cv;
  }
}

// ----------------------------------------------------------------------------------------------
struct Dims {
  int64_t K, N, nd, F, TB, H, nl, te, ce;
  std::vector<int64_t> in;  // input width of each trunk layer
  std::vector<bool> skip;   // does layer i also read the trunk input E?
};

Dims dims(const Tensor& x, const Tensor& dirs, const std::vector<double>& freqs,
          int64_t trunk_bands, const std::vector<Tensor>& p,
          const std::vector<int64_t>& skip_layers) {
  const int64_t nl = (static_cast<int64_t>(p.size()) - 6) / 2;
  TORCH_CHECK(nl >= 1 && static_cast<int64_t>(p.size()) == 2 * nl + 6,
              "object_field: expected 2 * num_layers + 6 parameter tensors, got ", p.size());
  Dims d;
  d.K = x.size(0);
  d.N = x.size(1);
  d.nd = dirs.size(1);
  d.F = static_cast<int64_t>(freqs.size());
  d.TB = trunk_bands;
  d.H = p[0].size(1);
  d.nl = nl;
  d.te = 3 + d.nd * d.TB;
  d.ce = d.nd * (d.F - d.TB);
  d.skip.assign(nl, false);
  for (auto i : skip_layers) {
    TORCH_CHECK(i >= 1 && i < nl, "object_field: skip layer ", i, " out of range");
    d.skip[i] = true;
  }
  for (int64_t i = 0; i < nl; ++i) d.in.push_back(p[2 * i].size(2));
  return d;
}

// Pointers to model k's parameters (all stacked tensors are contiguous [K, ...]).
template <typename T>
struct Params {
  std::vector<const T*> w, b;
  const T *hw, *hb, *cw, *cb, *ow, *ob;
};

template <typename T>
Params<T> params_of(const std::vector<Tensor>& p, const Dims& d, int64_t k) {
  Params<T> q;
  for (int64_t i = 0; i < d.nl; ++i) {
    q.w.push_back(p[2 * i].data_ptr<T>() + k * d.H * d.in[i]);
    q.b.push_back(p[2 * i + 1].data_ptr<T>() + k * d.H);
  }
  const int64_t o = 2 * d.nl;
  q.hw = p[o].data_ptr<T>() + k * d.H;
  q.hb = p[o + 1].data_ptr<T>() + k;
  q.cw = p[o + 2].data_ptr<T>() + k * d.H * (d.H + d.ce);
  q.cb = p[o + 3].data_ptr<T>() + k * d.H;
  q.ow = p[o + 4].data_ptr<T>() + k * 3 * d.H;
  q.ob = p[o + 5].data_ptr<T>() + k * 3;
  return q;
}

// The encoding of n points xk [n, 3] of a model with directions D [nd, 3]: writes E [n, te]
// and Sc [n, ce]; s, c [n, nd] end up holding sin / cos of 2^F P0 (consumed). When s0, c0 are
// given they receive sin / cos of P0 (for the backward).
template <typename T>
void encode(const T* xk, const T* D, double f0, int64_t n, const Dims& d, T* s, T* c, T* E, T* Sc,
            T* s0, T* c0) {
  const int64_t nd = d.nd;
  T* DT = scratch<T>(15, 3 * nd);
  transpose(D, nd, 3, 3, DT, static_cast<T>(f0));  // [3, nd], scaled by f0
  gemm<T>(n, nd, 3, xk, 3, 1, DT, nd, s, nd, false);  // P0 = f0 x D^T
  sincos<T>(s, c, n * nd);
  if (s0) {
    std::memcpy(s0, s, sizeof(T) * n * nd);
    std::memcpy(c0, c, sizeof(T) * n * nd);
  }
  for (int64_t r = 0; r < n; ++r) {
    T* __restrict sr = s + r * nd;
    T* __restrict cr = c + r * nd;
    T* er = E + r * d.te;
    er[0] = xk[3 * r], er[1] = xk[3 * r + 1], er[2] = xk[3 * r + 2];
#if BATCHFIELD_AVX512
    if constexpr (std::is_same_v<T, float>) {
      // 16 directions at a time, their sine and cosine kept in registers through the bands
      for (int64_t j0 = 0; j0 < nd; j0 += 16) {
        const __mmask16 m = lanes(nd - j0);
        __m512 sv = _mm512_maskz_loadu_ps(m, sr + j0), cv = _mm512_maskz_loadu_ps(m, cr + j0);
        for (int64_t l = 0; l < d.F; ++l) {
          T* dst = l < d.TB ? er + 3 + l * nd : Sc + r * d.ce + (l - d.TB) * nd;
          _mm512_mask_storeu_ps(dst + j0, m, sv);
          const __m512 next = _mm512_mul_ps(_mm512_add_ps(sv, sv), cv);
          cv = _mm512_mul_ps(_mm512_sub_ps(cv, sv), _mm512_add_ps(cv, sv));
          sv = next;
        }
      }
      continue;
    }
#endif
    for (int64_t l = 0; l < d.F; ++l) {
      T* __restrict dst = l < d.TB ? er + 3 + l * nd : Sc + r * d.ce + (l - d.TB) * nd;
#pragma omp simd
      for (int64_t j = 0; j < nd; ++j) {
        const T sv = sr[j], cv = cr[j];
        dst[j] = sv;
        sr[j] = T(2) * sv * cv;
        cr[j] = (cv - sv) * (cv + sv);
      }
    }
  }
}

// dL/dP0[r, j] = sum_l 2^l dL/dS_l[r, j] cos(2^l P0[r, j]), the cosines from the same recursion
// started at s, c = sin / cos of P0 (consumed). gS: [n, nd*TB] (trunk sines), gSc: [n, ce].
template <typename T>
void encode_backward(T* s, T* c, int64_t n, const Dims& d, const T* gS, const T* gSc, T* gp0) {
  const int64_t nd = d.nd, ls = nd * d.TB;
  for (int64_t r = 0; r < n; ++r) {
    T* __restrict sr = s + r * nd;
    T* __restrict cr = c + r * nd;
    T* __restrict acc = gp0 + r * nd;
#if BATCHFIELD_AVX512
    if constexpr (std::is_same_v<T, float>) {
      for (int64_t j0 = 0; j0 < nd; j0 += 16) {
        const __mmask16 m = lanes(nd - j0);
        __m512 sv = _mm512_maskz_loadu_ps(m, sr + j0), cv = _mm512_maskz_loadu_ps(m, cr + j0);
        __m512 a = _mm512_setzero_ps(), scale = _mm512_set1_ps(1.0f);
        for (int64_t l = 0; l < d.F; ++l) {
          const T* g = l < d.TB ? gS + r * ls + l * nd : gSc + r * d.ce + (l - d.TB) * nd;
          const __m512 gv = _mm512_mul_ps(scale, _mm512_maskz_loadu_ps(m, g + j0));
          a = _mm512_fmadd_ps(gv, cv, a);
          const __m512 next = _mm512_mul_ps(_mm512_add_ps(sv, sv), cv);
          cv = _mm512_mul_ps(_mm512_sub_ps(cv, sv), _mm512_add_ps(cv, sv));
          sv = next;
          scale = _mm512_add_ps(scale, scale);
        }
        _mm512_mask_storeu_ps(acc + j0, m, a);
      }
      continue;
    }
#endif
    for (int64_t j = 0; j < nd; ++j) acc[j] = T(0);
    T scale = T(1);
    for (int64_t l = 0; l < d.F; ++l) {
      const T* __restrict g = l < d.TB ? gS + r * ls + l * nd : gSc + r * d.ce + (l - d.TB) * nd;
#pragma omp simd
      for (int64_t j = 0; j < nd; ++j) {
        const T sv = sr[j], cv = cr[j];
        acc[j] += scale * g[j] * cv;
        sr[j] = T(2) * sv * cv;
        cr[j] = (cv - sv) * (cv + sv);
      }
      scale *= T(2);
    }
  }
}

// g[n, o] = h[n, o] > 0 ? g[n, o] : 0, in place, and gb[o] (+)= sum_n g[n, o].
template <typename T>
void relu_backward(T* __restrict g, const T* __restrict h, T* __restrict gb, int64_t n, int64_t H,
                   bool accumulate) {
  if (!accumulate)
    for (int64_t o = 0; o < H; ++o) gb[o] = T(0);
  for (int64_t r = 0; r < n; ++r) {
    T* __restrict row = g + r * H;
    const T* __restrict hr = h + r * H;
#pragma omp simd
    for (int64_t o = 0; o < H; ++o) {
      const T v = hr[o] > T(0) ? row[o] : T(0);
      row[o] = v;
      gb[o] += v;
    }
  }
}

template <typename T>
T dot(const T* __restrict a, const T* __restrict b, int64_t n) {
  T z = T(0);
#pragma omp simd reduction(+ : z)
  for (int64_t i = 0; i < n; ++i) z += a[i] * b[i];
  return z;
}

// One row of the colour output's backward: the colour layer's pre-activation gradient
// g = relu'(c) * (go W_o) with its bias gradient, and W_o's gradient += go^T c.
template <typename T>
void colour_out_backward(const T* __restrict c, const T* go, const T* __restrict ow,
                         T* __restrict g, T* __restrict gcb, T* __restrict gow, int64_t H) {
  const T g0 = go[0], g1 = go[1], g2 = go[2];
#pragma omp simd
  for (int64_t u = 0; u < H; ++u) {
    const T v = g0 * ow[u] + g1 * ow[H + u] + g2 * ow[2 * H + u];
    const T m = c[u] > T(0) ? v : T(0);
    g[u] = m;
    gcb[u] += m;
    gow[u] += g0 * c[u];
    gow[H + u] += g1 * c[u];
    gow[2 * H + u] += g2 * c[u];
  }
}

// One row of the occupancy head's backward folded into the last trunk layer's ReLU backward:
// dh += gl * w_head, then relu'(h); W_head's gradient += gl h, the layer's bias gradient += g.
template <typename T>
void head_backward(const T* __restrict h, T gl, const T* __restrict hw, T* __restrict g,
                   T* __restrict ghw, T* __restrict gb, int64_t H) {
#pragma omp simd
  for (int64_t u = 0; u < H; ++u) {
    ghw[u] += gl * h[u];
    const T v = h[u] > T(0) ? g[u] + gl * hw[u] : T(0);
    g[u] = v;
    gb[u] += v;
  }
}

// A task's rows in chunks of at most g_chunk_rows, split evenly (an object's 1200 rows: two of
// 600; a block of the background's 8400: nine of 934), so that each chunk's matrices stay in
// cache and the per-thread scratch stays bounded whatever the number of points. One model on
// 2 threads, 16,800 points, forward + backward + AdamW, unchunked -> 1024-row chunks: hidden 128
// 65 -> 52 ms, hidden 256 239 -> 168 ms (the layer path: 85 and 237 ms); 200 objects unchanged.
int64_t g_chunk_rows = 1024;

template <typename F>
void for_each_chunk(int64_t n, const F& body) {
  const int64_t chunks = std::max<int64_t>(1, (n + g_chunk_rows - 1) / g_chunk_rows);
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

// Run body(k, block, n0, n) over every model k and row block [n0, n0 + n) of its points on the
// intra-op threads, handing tasks out one at a time, so a thread slowed down (a busy core) takes
// fewer of them instead of holding up the others.
template <typename F>
void for_each_task(int64_t K, int64_t N, int64_t blocks, const F& body) {
  const int64_t rows = (N + blocks - 1) / blocks;
  auto run = [&](int64_t t) {
    const int64_t k = t / blocks, block = t % blocks, n0 = block * rows;
    const int64_t n = std::min(rows, N - n0);
    if (n > 0) body(k, block, n0, n);
  };
  const int64_t count = K * blocks;
  const int64_t tasks = std::min<int64_t>(count, at::get_num_threads());
  if (tasks <= 1) {
    at::AutoDispatchBelowADInplaceOrView guard;
    for (int64_t t = 0; t < count; ++t) run(t);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
    // worker threads do not inherit the caller's autograd state: skip autograd dispatch here
    at::AutoDispatchBelowADInplaceOrView guard;
    for (int64_t t = next.fetch_add(1); t < count; t = next.fetch_add(1)) run(t);
  });
}

}  // namespace

// Returns {logit [K,N,1], rgb [K,N,3], hidden [nl,K,N,H], c [K,N,H]}: the outputs and the
// activations the backward reads. With save = false (inference) the last two are empty and
// each model's intermediates live in per-thread scratch, so memory does not grow with K.
std::vector<Tensor> forward(const Tensor& x, const Tensor& dirs, const std::vector<double>& freqs,
                            int64_t trunk_bands, const std::vector<Tensor>& params,
                            const std::vector<int64_t>& skip_layers, bool save) {
  const Dims d = dims(x, dirs, freqs, trunk_bands, params, skip_layers);
  auto opts = x.options();
  const int64_t S = save ? d.K : 0;
  Tensor hidden = at::empty({d.nl, S, d.N, d.H}, opts), c = at::empty({S, d.N, d.H}, opts);
  Tensor logit = at::empty({d.K, d.N, 1}, opts), rgb = at::empty({d.K, d.N, 3}, opts);
  const int64_t H = d.H, N = d.N, K = d.K;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "object_field_forward", [&] {
    using T = scalar_t;
    for_each_task(K, N, row_blocks(K, N), [&](int64_t k, int64_t, int64_t task_n0, int64_t task_n) {
      const Params<T> p = params_of<T>(params, d, k);
      // every weight transposed once per task: [in, H] per layer, then [H + ce, H] and [H, 3]
      std::vector<int64_t> off(d.nl + 2);
      int64_t total = 0;
      for (int64_t i = 0; i < d.nl; ++i) off[i] = total, total += d.in[i] * H;
      off[d.nl] = total, total += (H + d.ce) * H;
      off[d.nl + 1] = total, total += 3 * H;
      T* WT = scratch<T>(4, total);
      for (int64_t i = 0; i < d.nl; ++i) transpose(p.w[i], H, d.in[i], d.in[i], WT + off[i]);
      transpose(p.cw, H, H + d.ce, H + d.ce, WT + off[d.nl]);
      transpose(p.ow, 3, H, H, WT + off[d.nl + 1]);
      for_each_chunk(task_n, [&](int64_t c0, int64_t n) {
        const int64_t n0 = task_n0 + c0;
        const T* xk = x.data_ptr<T>() + (k * N + n0) * 3;
        T* s = scratch<T>(0, n * d.nd);
        T* cs = scratch<T>(1, n * d.nd);
        T* E = scratch<T>(2, n * d.te);
        T* Sc = scratch<T>(3, n * d.ce);
        encode<T>(xk, dirs.data_ptr<T>() + k * d.nd * 3, freqs[0], n, d, s, cs, E, Sc, nullptr,
                  nullptr);
        const T* h = nullptr;
        for (int64_t i = 0; i < d.nl; ++i) {
          T* out = scratch<T>(5 + (i & 1), n * H);
          const T* Wi = WT + off[i];
          if (i == 0) {
            gemm<T>(n, H, d.te, E, d.te, 1, Wi, H, out, H, false, p.b[i], true);
          } else if (d.skip[i]) {
            gemm<T>(n, H, H, h, H, 1, Wi, H, out, H, false);
            gemm<T>(n, H, d.te, E, d.te, 1, Wi + H * H, H, out, H, true, p.b[i], true);
          } else {
            gemm<T>(n, H, H, h, H, 1, Wi, H, out, H, false, p.b[i], true);
          }
          if (save) save_copy(hidden.data_ptr<T>() + ((i * K + k) * N + n0) * H, out, n * H);
          h = out;
        }
        T* lg = logit.data_ptr<T>() + k * N + n0;
        for (int64_t r = 0; r < n; ++r) lg[r] = dot(h + r * H, p.hw, H) + p.hb[0];
        T* ck = scratch<T>(7, n * H);
        const T* Wc = WT + off[d.nl];
        if (d.ce > 0) {
          gemm<T>(n, H, H, h, H, 1, Wc, H, ck, H, false);
          gemm<T>(n, H, d.ce, Sc, d.ce, 1, Wc + H * H, H, ck, H, true, p.cb, true);
        } else {
          gemm<T>(n, H, H, h, H, 1, Wc, H, ck, H, false, p.cb, true);
        }
        if (save) save_copy(c.data_ptr<T>() + (k * N + n0) * H, ck, n * H);
        gemm<T>(n, 3, H, ck, H, 1, WT + off[d.nl + 1], 3, rgb.data_ptr<T>() + (k * N + n0) * 3, 3,
                false, p.ob);
      });
#if BATCHFIELD_AVX512
      _mm_sfence();  // the streamed stores are visible before the saved tensors are read
#endif
    });
  });
  rgb.sigmoid_();
  return {logit, rgb, hidden, c};
}

// Gradients {d_dirs (undefined unless need_dirs), d_params...} in the order of `params`.
std::vector<Tensor> backward(const Tensor& grad_logit, const Tensor& grad_rgb, const Tensor& x,
                             const Tensor& dirs, const std::vector<double>& freqs,
                             int64_t trunk_bands, const std::vector<Tensor>& params,
                             const std::vector<int64_t>& skip_layers, const Tensor& hidden,
                             const Tensor& c, const Tensor& rgb, bool need_dirs) {
  const Dims d = dims(x, dirs, freqs, trunk_bands, params, skip_layers);
  const int64_t H = d.H, N = d.N, K = d.K, nd = d.nd, ls = d.nd * d.TB;
  // one set of gradients per row block (summed at the end when a model's rows are split)
  const int64_t blocks = row_blocks(K, N);
  std::vector<std::vector<Tensor>> parts(blocks);  // [dirs, w0, b0, ..., ob] like `grads`
  for (int64_t q = 0; q < blocks; ++q) {
    // every task writes its model's slice of its block's set; later sets start at zero all the
    // same (a block of a model may be empty)
    auto like = [&](const Tensor& t) { return q == 0 ? at::empty_like(t) : at::zeros_like(t); };
    parts[q].push_back(need_dirs ? like(dirs) : Tensor());
    for (const Tensor& t : params) parts[q].push_back(like(t));
  }
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "object_field_backward", [&] {
    using T = scalar_t;
    for_each_task(K, N, blocks, [&](int64_t k, int64_t block, int64_t task_n0, int64_t task_n) {
      const Params<T> p = params_of<T>(params, d, k);
      auto& g = parts[block];
      auto grad_of = [&](int64_t index, int64_t per_model) {  // parameter `index`'s slice
        return g[1 + index].template data_ptr<T>() + k * per_model;
      };
      T* gdT = need_dirs ? scratch<T>(12, 3 * nd) : nullptr;  // [3, nd], summed over the chunks
      // chunks of rows, their weight and bias gradients summed (the first chunk starts them)
      for_each_chunk(task_n, [&](int64_t c0, int64_t n) {
        const int64_t n0 = task_n0 + c0;
        const bool acc = c0 > 0;
        const T* xk = x.data_ptr<T>() + (k * N + n0) * 3;
        // the encoding, recomputed in cache rather than read back from memory
        T* s = scratch<T>(0, n * nd);
        T* cs = scratch<T>(1, n * nd);
        T* E = scratch<T>(2, n * d.te);
        T* Sc = scratch<T>(3, n * d.ce);
        T* s0 = need_dirs ? scratch<T>(8, n * nd) : nullptr;
        T* cz = need_dirs ? scratch<T>(9, n * nd) : nullptr;
        encode<T>(xk, dirs.data_ptr<T>() + k * nd * 3, freqs[0], n, d, s, cs, E, Sc, s0, cz);
        auto hidden_of = [&](int64_t i) {
          return hidden.data_ptr<T>() + ((i * K + k) * N + n0) * H;
        };
        const T* h_last = hidden_of(d.nl - 1);
        const T* ck = c.data_ptr<T>() + (k * N + n0) * H;
        const int64_t o = 2 * d.nl;  // index of the occupancy head's weight in params
        // colour output (sigmoid backward) and the colour layer's ReLU backward, one pass
        T* gc = scratch<T>(4, n * H);
        T *gow = grad_of(o + 4, 3 * H), *gob = grad_of(o + 5, 3), *gcb = grad_of(o + 3, H);
        if (!acc) {
          std::fill(gow, gow + 3 * H, T(0));
          std::fill(gob, gob + 3, T(0));
          std::fill(gcb, gcb + H, T(0));
        }
        const T* rk = rgb.data_ptr<T>() + (k * N + n0) * 3;
        const T* grk = grad_rgb.data_ptr<T>() + (k * N + n0) * 3;
        for (int64_t r = 0; r < n; ++r) {
          T go[3];
          for (int j = 0; j < 3; ++j) {
            const T y = rk[3 * r + j];
            go[j] = grk[3 * r + j] * (T(1) - y) * y;
            gob[j] += go[j];
          }
          colour_out_backward(ck + r * H, go, p.ow, gc + r * H, gcb, gow, H);
        }
        // colour layer: weights, and the gradients of its inputs h and colour sines
        T* gcw = grad_of(o + 2, H * (H + d.ce));
        gemm<T>(H, H, n, gc, 1, H, h_last, H, gcw, H + d.ce, acc);
        if (d.ce > 0) gemm<T>(H, d.ce, n, gc, 1, H, Sc, d.ce, gcw + H, H + d.ce, acc);
        T* gh = scratch<T>(5, n * H);
        T* gh2 = scratch<T>(6, n * H);
        gemm<T>(n, H, H, gc, H, 1, p.cw, H + d.ce, gh, H, false);
        T* gSc = need_dirs && d.ce > 0 ? scratch<T>(7, n * d.ce) : nullptr;
        if (gSc) gemm<T>(n, d.ce, H, gc, H, 1, p.cw + H, H + d.ce, gSc, d.ce, false);
        // occupancy head, folded into the last trunk layer's ReLU backward
        {
          const T* gl = grad_logit.data_ptr<T>() + k * N + n0;
          T *ghw = grad_of(o, H), *ghb = grad_of(o + 1, 1), *gb = grad_of(2 * (d.nl - 1) + 1, H);
          if (!acc) {
            std::fill(ghw, ghw + H, T(0));
            std::fill(gb, gb + H, T(0));
          }
          T sum = acc ? ghb[0] : T(0);
          for (int64_t r = 0; r < n; ++r) {
            const T gr = gl[r];
            sum += gr;
            head_backward(h_last + r * H, gr, p.hw, gh + r * H, ghw, gb, H);
          }
          ghb[0] = sum;
        }
        // trunk, last layer first; gS [n, nd*TB] collects dL/d(trunk sines) from every layer
        // that reads them
        T* gS = need_dirs ? scratch<T>(10, n * ls) : nullptr;
        bool gS_started = false;
        for (int64_t i = d.nl - 1; i >= 0; --i) {
          T* gz = gh;  // this layer's pre-activation gradient
          if (i < d.nl - 1) relu_backward<T>(gz, hidden_of(i), grad_of(2 * i + 1, H), n, H, acc);
          const int64_t in = d.in[i];
          T* gw = grad_of(2 * i, H * in);
          const T* w = p.w[i];
          if (i == 0) {
            gemm<T>(H, d.te, n, gz, 1, H, E, d.te, gw, d.te, acc);
            if (need_dirs) gemm<T>(n, ls, H, gz, H, 1, w + 3, in, gS, ls, gS_started);
            gS_started = true;
            continue;
          }
          gemm<T>(H, H, n, gz, 1, H, hidden_of(i - 1), H, gw, in, acc);
          if (d.skip[i]) {
            gemm<T>(H, d.te, n, gz, 1, H, E, d.te, gw + H, in, acc);
            if (need_dirs) gemm<T>(n, ls, H, gz, H, 1, w + H + 3, in, gS, ls, gS_started);
            gS_started = true;
          }
          gemm<T>(n, H, H, gz, H, 1, w, in, gh2, H, false);  // dL/dh_{i-1}
          std::swap(gh, gh2);
        }
        if (!need_dirs) return;
        // encoding: dD = f0 (dL/dP0)^T x
        T* gp0 = scratch<T>(11, n * nd);
        encode_backward<T>(s0, cz, n, d, gS, gSc, gp0);
        gemm<T>(3, nd, n, xk, 1, 3, gp0, nd, gdT, nd, acc);
      });
      if (need_dirs)
        transpose(gdT, 3, nd, nd, g[0].template data_ptr<T>() + k * nd * 3,
                  static_cast<T>(freqs[0]));
    });
  });
  std::vector<Tensor>& grads = parts[0];
  for (int64_t q = 1; q < blocks; ++q)
    for (size_t i = 0; i < grads.size(); ++i)
      if (grads[i].defined()) grads[i].add_(parts[q][i]);
  return grads;
}

// C = (accumulate ? C : 0) + A B (+ bias, ReLU) through the kernel's product, for tests and
// benchmarks: C [M, W] and B [K, W] contiguous along their rows, A [M, K] with any strides.
void gemm_op(Tensor C, const Tensor& A, const Tensor& B, bool accumulate,
             const c10::optional<Tensor>& bias, bool relu) {
  TORCH_CHECK(C.dim() == 2 && A.dim() == 2 && B.dim() == 2, "gemm: 2-d tensors expected");
  TORCH_CHECK(A.size(0) == C.size(0) && A.size(1) == B.size(0) && B.size(1) == C.size(1),
              "gemm: shapes do not match: C ", C.sizes(), ", A ", A.sizes(), ", B ", B.sizes());
  TORCH_CHECK(C.stride(1) == 1 && B.stride(1) == 1, "gemm: C and B must be contiguous along rows");
  TORCH_CHECK(A.scalar_type() == C.scalar_type() && B.scalar_type() == C.scalar_type(),
              "gemm: dtypes differ");
  TORCH_CHECK(!bias || (bias->is_contiguous() && bias->numel() == C.size(1)),
              "gemm: bias must be contiguous with W elements");
  AT_DISPATCH_FLOATING_TYPES(C.scalar_type(), "object_field_gemm", [&] {
    at::AutoDispatchBelowADInplaceOrView guard;
    gemm<scalar_t>(C.size(0), C.size(1), A.size(1), A.data_ptr<scalar_t>(), A.stride(0),
                   A.stride(1), B.data_ptr<scalar_t>(), B.stride(0), C.data_ptr<scalar_t>(),
                   C.stride(0), accumulate, bias ? bias->data_ptr<scalar_t>() : nullptr, relu);
  });
}

bool own_gemm_available() { return BATCHFIELD_AVX512 != 0; }

void set_own_gemm(bool on) { g_own_gemm.store(on); }

bool own_gemm_used() { return own_gemm_available() && g_own_gemm.load(); }


// ----------------------------------------------------------------------------------------------
// The generic engine: any program of dense layers over stacked models.
//
// A program is a list of layers; layer l reads the concatenation of its sources (input pieces
// 0 .. P-1, or the outputs P + j of earlier layers j), multiplies by its weight [K, out, in]
// (nn.Linear's layout), adds its bias [K, out] and applies its activation (0 identity, 1 ReLU,
// 2 sigmoid). StackedMLP (a chain with skips and a head) and OccupancyColourMLP (a trunk, an
// occupancy head and a colour branch that reads the trunk and colour features) are programs.
// Each model (and, in the forward, each block of its rows) runs on one thread, with the same
// product as the object field's kernel; the backward reads the saved layer outputs.

// the engine's per-thread scratch buffers (slots of scratch(); the object field uses 0 .. 12, 15)
enum ChainScratch : int { kChainWeightsT = 13, kChainGrads = 14 };

struct Program {
  int64_t K = 0, N = 0, P = 0, L = 0;
  std::vector<int64_t> in_width;   // per input piece
  std::vector<int64_t> out_width;  // per layer
  std::vector<int64_t> in_total;   // per layer: sum of its sources' widths
};

int64_t source_width(const Program& p, int64_t s) {
  return s < p.P ? p.in_width[s] : p.out_width[s - p.P];
}

Program check_program(const std::vector<Tensor>& inputs, const std::vector<Tensor>& weights,
                      const std::vector<c10::optional<Tensor>>& biases,
                      const std::vector<std::vector<int64_t>>& sources,
                      const std::vector<int64_t>& acts) {
  Program p;
  TORCH_CHECK(!inputs.empty(), "chain: no input");
  TORCH_CHECK(!weights.empty(), "chain: no layer");
  p.P = static_cast<int64_t>(inputs.size());
  p.L = static_cast<int64_t>(weights.size());
  TORCH_CHECK(static_cast<int64_t>(biases.size()) == p.L &&
                  static_cast<int64_t>(sources.size()) == p.L &&
                  static_cast<int64_t>(acts.size()) == p.L,
              "chain: one bias, source list and activation per layer");
  const auto dtype = inputs[0].scalar_type();
  for (int64_t i = 0; i < p.P; ++i) {
    const Tensor& x = inputs[i];
    TORCH_CHECK(x.dim() == 3 && x.is_contiguous() && x.scalar_type() == dtype && x.is_cpu(),
                "chain: input ", i, " must be a contiguous CPU tensor [K, N, width]");
    if (i == 0) p.K = x.size(0), p.N = x.size(1);
    TORCH_CHECK(x.size(0) == p.K && x.size(1) == p.N, "chain: input ", i, " is not [K, N, *]");
    p.in_width.push_back(x.size(2));
  }
  for (int64_t l = 0; l < p.L; ++l) {
    const Tensor& w = weights[l];
    TORCH_CHECK(w.dim() == 3 && w.is_contiguous() && w.scalar_type() == dtype && w.size(0) == p.K,
                "chain: weight ", l, " must be a contiguous [K, out, in] tensor of the inputs' dtype");
    TORCH_CHECK(!sources[l].empty(), "chain: layer ", l, " reads nothing");
    int64_t total = 0;
    for (int64_t s : sources[l]) {
      TORCH_CHECK(s >= 0 && s < p.P + l, "chain: layer ", l, " reads source ", s,
                  " (inputs 0..", p.P - 1, ", then earlier layers)");
      total += source_width(p, s);
    }
    TORCH_CHECK(w.size(2) == total, "chain: weight ", l, " has ", w.size(2),
                " inputs, its sources give ", total);
    if (biases[l].has_value()) {
      const Tensor& b = *biases[l];
      TORCH_CHECK(b.dim() == 2 && b.is_contiguous() && b.size(0) == p.K && b.size(1) == w.size(1) &&
                      b.scalar_type() == dtype,
                  "chain: bias ", l, " must be a contiguous [K, out] tensor");
    }
    TORCH_CHECK(acts[l] >= 0 && acts[l] <= 2, "chain: activation codes are 0, 1, 2");
    p.out_width.push_back(w.size(1));
    p.in_total.push_back(total);
  }
  return p;
}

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
  for (Tensor& t : g_pool) {
    if (t.storage().use_count() == 1 && t.numel() == numel &&
        t.scalar_type() == opts.dtype().toScalarType()) {
      return on(t);
    }
  }
  Tensor t = at::empty({numel}, opts);
  if (g_pool.size() < kPoolMax) g_pool.push_back(t);
  return on(t);
}

template <typename T>
void apply_sigmoid(T* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = T(1) / (T(1) + std::exp(-y[i]));
}

// Every layer's output [K, N, out_l] (the program's results and the backward's saved state).
std::vector<Tensor> chain_forward(const std::vector<Tensor>& inputs, const std::vector<Tensor>& weights,
                                  const std::vector<c10::optional<Tensor>>& biases,
                                  const std::vector<std::vector<int64_t>>& sources,
                                  const std::vector<int64_t>& acts) {
  const Program p = check_program(inputs, weights, biases, sources, acts);
  std::vector<Tensor> outs;
  for (int64_t l = 0; l < p.L; ++l)
    outs.push_back(pooled_empty({p.K, p.N, p.out_width[l]}, inputs[0].options()));
  AT_DISPATCH_FLOATING_TYPES(inputs[0].scalar_type(), "chain_forward", [&] {
    using T = scalar_t;
    for_each_task(p.K, p.N, row_blocks(p.K, p.N), [&](int64_t k, int64_t, int64_t n0, int64_t n) {
      // the weights transposed once per task: [in_l, out_l], contiguous along the outputs
      int64_t total = 0;
      std::vector<int64_t> off(p.L);
      for (int64_t l = 0; l < p.L; ++l) off[l] = total, total += p.in_total[l] * p.out_width[l];
      T* wt = scratch<T>(kChainWeightsT, total);
      for (int64_t l = 0; l < p.L; ++l) {
        const T* w = weights[l].data_ptr<T>() + k * p.out_width[l] * p.in_total[l];
        transpose(w, p.out_width[l], p.in_total[l], p.in_total[l], wt + off[l]);
      }
      for (int64_t l = 0; l < p.L; ++l) {
        const int64_t o = p.out_width[l];
        T* y = outs[l].data_ptr<T>() + (k * p.N + n0) * o;
        const T* b = biases[l].has_value() ? biases[l]->data_ptr<T>() + k * o : nullptr;
        int64_t col = 0;
        const int64_t last = static_cast<int64_t>(sources[l].size()) - 1;
        for (int64_t i = 0; i <= last; ++i) {
          const int64_t s = sources[l][i], d = source_width(p, s);
          const T* x = s < p.P ? inputs[s].data_ptr<T>() + (k * p.N + n0) * d
                               : outs[s - p.P].data_ptr<T>() + (k * p.N + n0) * d;
          gemm(n, o, d, x, d, int64_t(1), wt + off[l] + col * o, o, y, o, i > 0,
               i == last ? b : nullptr, i == last && acts[l] == 1);
          col += d;
        }
        if (acts[l] == 2) apply_sigmoid(y, n * o);
      }
    });
  });
  return outs;
}

// Gradients of every input piece (empty where not needed), every weight and every bias (empty
// where the layer has none), given the gradients of some layer outputs (None: zero) and the
// saved outputs of chain_forward.
std::vector<Tensor> chain_backward(const std::vector<c10::optional<Tensor>>& grad_outs,
                                   const std::vector<Tensor>& inputs, const std::vector<Tensor>& weights,
                                   const std::vector<c10::optional<Tensor>>& biases,
                                   const std::vector<std::vector<int64_t>>& sources,
                                   const std::vector<int64_t>& acts, const std::vector<Tensor>& outs,
                                   const std::vector<bool>& input_grad) {
  const Program p = check_program(inputs, weights, biases, sources, acts);
  TORCH_CHECK(static_cast<int64_t>(grad_outs.size()) == p.L && static_cast<int64_t>(outs.size()) == p.L &&
                  static_cast<int64_t>(input_grad.size()) == p.P,
              "chain_backward: one gradient and one saved output per layer, one flag per input");
  std::vector<bool> read(p.L, false);  // outputs the backward reads: sources of later layers
  for (int64_t l = 0; l < p.L; ++l)
    for (int64_t s : sources[l])
      if (s >= p.P) read[s - p.P] = true;
  for (int64_t l = 0; l < p.L; ++l) {
    // an identity layer that no layer reads needs no saved output (an empty tensor may stand in)
    const bool needed = read[l] || acts[l] != 0;
    TORCH_CHECK((!needed && outs[l].numel() == 0) ||
                    (outs[l].is_contiguous() &&
                     outs[l].sizes() == at::IntArrayRef({p.K, p.N, p.out_width[l]})),
                "chain_backward: saved output ", l, " has the wrong shape");
    if (grad_outs[l].has_value())
      TORCH_CHECK(grad_outs[l]->is_contiguous() &&
                      grad_outs[l]->sizes() == at::IntArrayRef({p.K, p.N, p.out_width[l]}),
                  "chain_backward: gradient ", l, " has the wrong shape");
  }
  const auto opts = inputs[0].options();
  std::vector<Tensor> result;
  for (int64_t i = 0; i < p.P; ++i)
    result.push_back(input_grad[i] ? at::zeros({p.K, p.N, p.in_width[i]}, opts) : at::empty({0}, opts));
  // row blocks of one model run on different threads: each writes its own weight-gradient rows
  const int64_t blocks = row_blocks(p.K, p.N);
  std::vector<Tensor> dw, db;
  for (int64_t l = 0; l < p.L; ++l) {
    dw.push_back(at::empty({blocks, p.K, p.out_width[l], p.in_total[l]}, opts));
    db.push_back(at::empty({blocks, p.K, p.out_width[l]}, opts));
  }
  AT_DISPATCH_FLOATING_TYPES(inputs[0].scalar_type(), "chain_backward", [&] {
    using T = scalar_t;
    for_each_task(p.K, p.N, blocks, [&](int64_t k, int64_t block, int64_t n0, int64_t n) {
      std::vector<int64_t> goff(p.L);
      int64_t total = 0;
      for (int64_t l = 0; l < p.L; ++l) goff[l] = total, total += n * p.out_width[l];
      T* g = scratch<T>(kChainGrads, total);
      for (int64_t l = 0; l < p.L; ++l) {
        const int64_t count = n * p.out_width[l];
        if (grad_outs[l].has_value())
          std::memcpy(g + goff[l], grad_outs[l]->data_ptr<T>() + (k * p.N + n0) * p.out_width[l],
                      sizeof(T) * count);
        else
          std::fill(g + goff[l], g + goff[l] + count, T(0));
      }
      for (int64_t l = p.L - 1; l >= 0; --l) {
        const int64_t o = p.out_width[l], in = p.in_total[l];
        T* gl = g + goff[l];
        const T* y = outs[l].numel() ? outs[l].data_ptr<T>() + (k * p.N + n0) * o : nullptr;
        if (acts[l] == 1) {
          for (int64_t i = 0; i < n * o; ++i) gl[i] = y[i] > T(0) ? gl[i] : T(0);
        } else if (acts[l] == 2) {
          for (int64_t i = 0; i < n * o; ++i) gl[i] *= y[i] * (T(1) - y[i]);
        }
        T* dbl = db[l].data_ptr<T>() + (block * p.K + k) * o;
        std::fill(dbl, dbl + o, T(0));
        for (int64_t r = 0; r < n; ++r)
          for (int64_t c = 0; c < o; ++c) dbl[c] += gl[r * o + c];
        T* dwl = dw[l].data_ptr<T>() + (block * p.K + k) * o * in;
        const T* w = weights[l].data_ptr<T>() + k * o * in;
        int64_t col = 0;
        for (int64_t s : sources[l]) {
          const int64_t d = source_width(p, s);
          const T* x = s < p.P ? inputs[s].data_ptr<T>() + (k * p.N + n0) * d
                               : outs[s - p.P].data_ptr<T>() + (k * p.N + n0) * d;
          // dW[:, col:col+d] = g^T x   ([o, n] x [n, d])
          gemm(o, d, n, gl, int64_t(1), o, x, d, dwl + col, in, false);
          // d source += g W[:, col:col+d]   ([n, o] x [o, d])
          T* gx = nullptr;
          if (s >= p.P) {
            gx = g + goff[s - p.P];
          } else if (input_grad[s]) {
            gx = result[s].data_ptr<T>() + (k * p.N + n0) * d;
          }
          if (gx != nullptr) gemm(n, d, o, gl, o, int64_t(1), w + col, in, gx, d, true);
          col += d;
        }
      }
    });
  });
  for (int64_t l = 0; l < p.L; ++l) result.push_back(blocks == 1 ? dw[l][0] : dw[l].sum(0));
  for (int64_t l = 0; l < p.L; ++l)
    result.push_back(biases[l].has_value() ? (blocks == 1 ? db[l][0] : db[l].sum(0)) : at::empty({0}, opts));
  return result;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "fused occupancy-colour field: forward for K stacked models");
  m.def("backward", &backward, "fused occupancy-colour field: backward for K stacked models");
  m.def("chain_forward", &chain_forward, "generic engine: every layer output of a program");
  m.def("chain_backward", &chain_backward, "generic engine: input, weight and bias gradients");
  m.def("gemm", &gemm_op, "the kernel's matrix product (tests, benchmarks)", py::arg("C"),
        py::arg("A"), py::arg("B"), py::arg("accumulate") = false, py::arg("bias") = py::none(),
        py::arg("relu") = false);
  m.def(
      "set_chunk_rows",
      [](int64_t rows) {
        const int64_t previous = g_chunk_rows;
        g_chunk_rows = std::max<int64_t>(1, rows);
        return previous;
      },
      "at most this many rows of a task at a time (default 1024); returns the previous value");
  m.def("own_gemm_available", &own_gemm_available,
        "whether this build has the AVX-512 float32 micro-kernel");
  m.def("set_own_gemm", &set_own_gemm,
        "float32 products: the micro-kernel (true, the default) or at::mm (false)");
  m.def("own_gemm_used", &own_gemm_used, "whether float32 products run in the micro-kernel");
}
