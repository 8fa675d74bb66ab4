// batchfield's fused CPU engine: many stacked models of one architecture, forward and backward.
//
// A *program* is a list of dense layers over K stacked models. Layer l reads the concatenation
// of its sources (input pieces 0 .. P-1, or the outputs P + j of earlier layers j), multiplies it
// by its weight [K, out, in] (nn.Linear's layout), adds its bias [K, out] and applies its
// activation (0 identity, 1 ReLU, 2 sigmoid). Every StackedMLP (any depth and widths, skip
// layers, heads) and OccupancyColourMLP (a trunk, an occupancy head and a colour branch that
// reads the trunk and extra features) is a program.
//
// A program may start with *Fourier stages*, one per input, that compute its input pieces from
// points x [K, N, D] instead of reading them:
//   P0 = f0 x D_k^T                          [N, nd]   (D_k the model's nd directions, [nd, D])
//   band l = sin(2^l P0) (and cos(2^l P0)),  l = 0 .. F-1
//   stage pieces: x, then the bands groups[g] .. groups[g+1]-1, band after band, each band its nd
//   sines then (with cosines) its nd cosines; the program's pieces are the stages' pieces, stage
//   after stage (a NeRF-style field: the position's stage, then the view direction's).
// With per-point variances v [K, N, D] of the points (Gaussians with diagonal covariances), every
// band is damped as mip-NeRF's integrated encoding: band l times exp(-1/2 4^l f0^2 (D_k o D_k) v),
// the variance of its phase; the damping of band l + 1 is that of band l to the 4th power.
// NeRF's frequency encoding is the stage with D_k = I (sines and cosines); vMAP's icosahedral
// encoding the stage with the 21 trainable icosahedral axes (sines only), its bands split into
// the trunk's and the colour head's. The backward gives the directions their gradient.
//
// The batched autograd path evaluates each layer for all K models at once, so every operation
// streams [K, N, width] tensors through memory and runs the per-model products through batched
// GEMM. Here the K models are shared out over the threads instead: each model (and, when there
// are fewer models than threads, each block of its rows) runs on one thread, in chunks of rows
// whose matrices stay in that core's cache, with no autograd graph:
//  * every matrix is point-major ([N, width], rows contiguous), and every product is written so
//    that its output and its right operand are contiguous along the output's columns; then one
//    register-tiled micro-kernel (float32; AVX-512, or AVX2 + FMA) serves all of them with no
//    packing of the operands — at these sizes BLAS spends a third of its time packing;
//  * bias and ReLU are applied in the micro-kernel's store;
//  * every band's sines and cosines are computed from its own exact phase 2^l P0 (as accurate as
//    torch.sin at every band; no recursion from band to band, whose error doubles per band); the
//    backward recomputes the stage in cache rather than reading it back from memory, and reads
//    the saved layer outputs as autograd would.
// Without AVX-512 or AVX2 + FMA, and in float64, the same code runs its products through at::mm.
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

// ----------------------------------------------------------------------------------------------
// The product every layer is made of:
//   C[m, w] = (accumulate ? C[m, w] : 0) + sum_k A[m * sam + k * sak] * B[k * ldb + w]
// for m < M, w < W, then optionally + bias[w] and ReLU. C and B are contiguous along w; A is
// read one element at a time (broadcast), so any strides do, which lets A be a transposed view.
// The micro-kernels' common driver: the W <= kSlab columns of a product in blocks of nv_for(the
// vectors left) vectors of LANES floats (the last block's last vector partial), and the M rows in
// panels of 24 (a multiple of every tile height): a panel's rows of A stay in cache while every
// column block passes over them, and B, read once per panel, stays in L2. block(m0, rows, w0,
// width, nv) runs one block of one panel.
constexpr int64_t kSlab = 1024;  // at most this many columns per call (gemm cuts wider products)

template <int64_t LANES, typename NvFor, typename Block>
inline void for_each_block(int64_t M, int64_t W, const NvFor& nv_for, const Block& block) {
  TORCH_CHECK(W <= kSlab, "gemm: ", W, " columns in one call (at most ", kSlab, ")");
  int64_t starts[kSlab / LANES], widths[kSlab / LANES], nvs[kSlab / LANES], blocks = 0;
  for (int64_t w0 = 0, vectors = (W + LANES - 1) / LANES; vectors > 0; ++blocks) {
    const int64_t nv = nv_for(vectors);
    starts[blocks] = w0;
    widths[blocks] = std::min<int64_t>(LANES * nv, W - w0);
    nvs[blocks] = nv;
    w0 += widths[blocks];
    vectors -= nv;
  }
  constexpr int64_t PANEL = 24;
  for (int64_t m0 = 0; m0 < M; m0 += PANEL)
    for (int64_t q = 0; q < blocks; ++q)
      block(m0, std::min(PANEL, M - m0), starts[q], widths[q], nvs[q]);
}

// The instruction sets the micro-kernel is written for, as traits: a vector of LANES floats, its
// mask type, how many registers the tiles may use (the tile heights), and the column blocking.
#if BATCHFIELD_AVX512
struct Avx512 {
  using Vec = __m512;
  using Mask = __mmask16;
  static constexpr int64_t LANES = 16;
  static constexpr bool kAlwaysMasked = true;  // masked loads cost nothing extra here
  // accumulators within 32 registers
  static constexpr int max_rows(int nv) { return nv == 1 ? 24 : nv == 2 ? 12 : 8; }
  // column blocks of 3 vectors (48 columns) or 2, the last one masked: W = 87 runs as 48 + 39,
  // W = 42 as one block, so each block's pass over A does as much work as it can
  static int64_t vectors_per_block(int64_t vectors) {
    return vectors == 4 ? int64_t(2) : std::min<int64_t>(3, vectors);
  }
  // the first `count` of 16 lanes (all 16 when count >= 16)
  static Mask lanes(int64_t count) {
    return count >= 16 ? Mask(0xFFFF) : Mask((1u << count) - 1u);
  }
  static Vec zero() { return _mm512_setzero_ps(); }
  static Vec load(const float* p, Mask m) { return _mm512_maskz_loadu_ps(m, p); }
  static Vec load(const float* p) { return _mm512_loadu_ps(p); }
  static void store(float* p, Mask m, Vec x) { _mm512_mask_storeu_ps(p, m, x); }
  static void store(float* p, Vec x) { _mm512_storeu_ps(p, x); }
  static Vec broadcast(const float* p) { return _mm512_set1_ps(*p); }
  static Vec fmadd(Vec a, Vec b, Vec c) { return _mm512_fmadd_ps(a, b, c); }
  static Vec add(Vec a, Vec b) { return _mm512_add_ps(a, b); }
  // max(0, a), in this order: max returns its second operand when one is NaN, so a NaN stays NaN
  static Vec relu(Vec a) { return _mm512_max_ps(_mm512_setzero_ps(), a); }
};
#endif

#if BATCHFIELD_AVX2
struct Avx2 {
  using Vec = __m256;
  using Mask = __m256i;
  static constexpr int64_t LANES = 8;
  static constexpr bool kAlwaysMasked = false;  // vmaskmovps is slower than a plain load
  // accumulators within 16 registers
  static constexpr int max_rows(int nv) { return nv == 1 ? 12 : nv == 2 ? 6 : 4; }
  // column blocks of 2 vectors (16 columns; the 6 x 16 tile fills the registers best), one of
  // 3 or 1 for an odd count, the last one masked when W is not a multiple of 8
  static int64_t vectors_per_block(int64_t vectors) {
    return vectors == 3 ? int64_t(3) : std::min<int64_t>(2, vectors);
  }
  static Mask lanes(int64_t count) {
    alignas(32) static const int32_t table[16] = {-1, -1, -1, -1, -1, -1, -1, -1,
                                                  0,  0,  0,  0,  0,  0,  0,  0};
    return _mm256_loadu_si256(
        reinterpret_cast<const __m256i*>(table + 8 - std::min<int64_t>(8, count)));
  }
  static Vec zero() { return _mm256_setzero_ps(); }
  static Vec load(const float* p, Mask m) { return _mm256_maskload_ps(p, m); }
  static Vec load(const float* p) { return _mm256_loadu_ps(p); }
  static void store(float* p, Mask m, Vec x) { _mm256_maskstore_ps(p, m, x); }
  static void store(float* p, Vec x) { _mm256_storeu_ps(p, x); }
  static Vec broadcast(const float* p) { return _mm256_broadcast_ss(p); }
  static Vec fmadd(Vec a, Vec b, Vec c) { return _mm256_fmadd_ps(a, b, c); }
  static Vec add(Vec a, Vec b) { return _mm256_add_ps(a, b); }
  static Vec relu(Vec a) { return _mm256_max_ps(_mm256_setzero_ps(), a); }  // NaN stays NaN
};
#endif

#if BATCHFIELD_OWN_GEMM
// Vector v of a block of NV: the last one masked when MASKED.
template <class ISA, int NV, bool MASKED>
inline typename ISA::Vec load_vec(const float* p, int v, typename ISA::Mask last) {
  if (MASKED && v == NV - 1) return ISA::load(p, last);
  return ISA::load(p);
}

template <class ISA, int NV, bool MASKED>
inline void store_vec(float* p, int v, typename ISA::Mask last, typename ISA::Vec x) {
  if (MASKED && v == NV - 1) {
    ISA::store(p, last, x);
  } else {
    ISA::store(p, x);
  }
}

// One tile: MR rows of C by NV vectors of LANES columns (the last one masked when MASKED), kept
// in registers over the whole k loop.
template <class ISA, int MR, int NV, bool MASKED>
inline void tile_f32(int64_t K, const float* A, int64_t sam, int64_t sak, const float* B,
                     int64_t ldb, float* C, int64_t ldc, bool accumulate,
                     typename ISA::Mask last, const float* bias, bool relu) {
  using Vec = typename ISA::Vec;
  constexpr int64_t L = ISA::LANES;
  Vec acc[MR][NV];
#pragma GCC unroll 16
  for (int r = 0; r < MR; ++r) {
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v)
      acc[r][v] =
          accumulate ? load_vec<ISA, NV, MASKED>(C + r * ldc + L * v, v, last) : ISA::zero();
  }
  for (int64_t k = 0; k < K; ++k) {
    Vec b[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) b[v] = load_vec<ISA, NV, MASKED>(B + k * ldb + L * v, v, last);
    const float* a = A + k * sak;
#pragma GCC unroll 16
    for (int r = 0; r < MR; ++r) {
      const Vec ar = ISA::broadcast(a + r * sam);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[r][v] = ISA::fmadd(ar, b[v], acc[r][v]);
    }
  }
#pragma GCC unroll 4
  for (int v = 0; v < NV; ++v) {
    const Vec bv = bias ? load_vec<ISA, NV, MASKED>(bias + L * v, v, last) : ISA::zero();
#pragma GCC unroll 16
    for (int r = 0; r < MR; ++r) {
      Vec o = bias ? ISA::add(acc[r][v], bv) : acc[r][v];
      if (relu) o = ISA::relu(o);
      store_vec<ISA, NV, MASKED>(C + r * ldc + L * v, v, last, o);
    }
  }
}

// All rows for one block of up to LANES * NV columns: tiles of the ISA's tallest height for NV,
// then one of the remainder.
template <class ISA, int NV, bool MASKED>
void rows_f32(int64_t M, int64_t K, const float* A, int64_t sam, int64_t sak, const float* B,
              int64_t ldb, float* C, int64_t ldc, bool accumulate, typename ISA::Mask last,
              const float* bias, bool relu) {
  constexpr int MAXR = ISA::max_rows(NV);
  int64_t m = 0;
  for (; m + MAXR <= M; m += MAXR)
    tile_f32<ISA, MAXR, NV, MASKED>(K, A + m * sam, sam, sak, B, ldb, C + m * ldc, ldc,
                                    accumulate, last, bias, relu);
  const int64_t rest = M - m;
  if (rest == 0) return;
  A += m * sam;
  C += m * ldc;
  switch (rest) {
#define BATCHFIELD_TILE(R)                                                                      \
  case R:                                                                                       \
    if constexpr (R < MAXR)                                                                     \
      tile_f32<ISA, R, NV, MASKED>(K, A, sam, sak, B, ldb, C, ldc, accumulate, last, bias,      \
                                   relu);                                                       \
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

// The product through the micro-kernel of ISA: column blocks of the ISA's width, each with its
// own instantiation (vectors per block, last vector masked or not).
template <class ISA>
void gemm_isa(int64_t M, int64_t W, int64_t K, const float* A, int64_t sam, int64_t sak,
              const float* B, int64_t ldb, float* C, int64_t ldc, bool accumulate,
              const float* bias, bool relu) {
  constexpr int64_t L = ISA::LANES;
  for_each_block<L>(M, W, ISA::vectors_per_block, [&](int64_t m0, int64_t rows, int64_t w0,
                                                      int64_t width, int64_t nv) {
    const float *Am = A + m0 * sam, *Bw = B + w0, *bw = bias ? bias + w0 : nullptr;
    float* Cm = C + m0 * ldc + w0;
    const int64_t tail = width - L * (nv - 1);
    const typename ISA::Mask last = ISA::lanes(tail);
    const auto run = [&](auto nv_c, auto masked_c) {
      rows_f32<ISA, decltype(nv_c)::value, decltype(masked_c)::value>(
          rows, K, Am, sam, sak, Bw, ldb, Cm, ldc, accumulate, last, bw, relu);
    };
    const auto with_mask = [&](auto nv_c) {
      if (ISA::kAlwaysMasked || tail < L) {
        run(nv_c, std::true_type{});
      } else {
        run(nv_c, std::false_type{});
      }
    };
    if (nv == 3) {
      with_mask(std::integral_constant<int, 3>{});
    } else if (nv == 2) {
      with_mask(std::integral_constant<int, 2>{});
    } else {
      with_mask(std::integral_constant<int, 1>{});
    }
  });
}

void gemm_f32(int64_t M, int64_t W, int64_t K, const float* A, int64_t sam, int64_t sak,
              const float* B, int64_t ldb, float* C, int64_t ldc, bool accumulate,
              const float* bias, bool relu) {
#if BATCHFIELD_AVX512
  gemm_isa<Avx512>(M, W, K, A, sam, sak, B, ldb, C, ldc, accumulate, bias, relu);
#else
  gemm_isa<Avx2>(M, W, K, A, sam, sak, B, ldb, C, ldc, accumulate, bias, relu);
#endif
}
#endif

template <typename T>
void gemm(int64_t M, int64_t W, int64_t K, const T* A, int64_t sam, int64_t sak, const T* B,
          int64_t ldb, T* C, int64_t ldc, bool accumulate, const T* bias = nullptr,
          bool relu = false) {
  if (M == 0 || W == 0) return;
#if BATCHFIELD_OWN_GEMM
  if constexpr (std::is_same_v<T, float>) {
    if (g_own_gemm.load(std::memory_order_relaxed)) {
      for (int64_t w0 = 0; w0 < W; w0 += kSlab)  // slabs of the driver's width
        gemm_f32(M, std::min(kSlab, W - w0), K, A, sam, sak, B + w0, ldb, C + w0, ldc, accumulate,
                 bias ? bias + w0 : nullptr, relu);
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
        row[w] = relu && v <= T(0) ? T(0) : v;  // (a NaN stays NaN, as in torch.relu)
      }
    }
  }
}

// dst[c * rows + r] = scale * src[r * ld + c]: a matrix [rows, cols] (row stride ld) transposed.
template <typename T>
void transpose(const T* src, int64_t rows, int64_t cols, int64_t ld, T* dst, T scale = T(1)) {
  int64_t r_done = 0, c_done = 0;  // rows and columns the vector tiles covered
#if BATCHFIELD_AVX512 || BATCHFIELD_AVX2
  if constexpr (std::is_same_v<T, float>) {
    // 8 x 8 tiles in AVX registers (a model's weights are transposed once per task: with few
    // points per model, as in packed evaluation, that was a third of the engine's time)
    r_done = rows - rows % 8, c_done = cols - cols % 8;
    const __m256 k = _mm256_set1_ps(scale);
    for (int64_t r0 = 0; r0 < r_done; r0 += 8)
      for (int64_t c0 = 0; c0 < c_done; c0 += 8) {
        __m256 v[8];
        for (int i = 0; i < 8; ++i) v[i] = _mm256_mul_ps(k, _mm256_loadu_ps(src + (r0 + i) * ld + c0));
        const __m256 t0 = _mm256_unpacklo_ps(v[0], v[1]), t1 = _mm256_unpackhi_ps(v[0], v[1]);
        const __m256 t2 = _mm256_unpacklo_ps(v[2], v[3]), t3 = _mm256_unpackhi_ps(v[2], v[3]);
        const __m256 t4 = _mm256_unpacklo_ps(v[4], v[5]), t5 = _mm256_unpackhi_ps(v[4], v[5]);
        const __m256 t6 = _mm256_unpacklo_ps(v[6], v[7]), t7 = _mm256_unpackhi_ps(v[6], v[7]);
        const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE);
        const __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE);
        const __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xEE);
        const __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xEE);
        const __m256 out[8] = {
            _mm256_permute2f128_ps(u0, u4, 0x20), _mm256_permute2f128_ps(u1, u5, 0x20),
            _mm256_permute2f128_ps(u2, u6, 0x20), _mm256_permute2f128_ps(u3, u7, 0x20),
            _mm256_permute2f128_ps(u0, u4, 0x31), _mm256_permute2f128_ps(u1, u5, 0x31),
            _mm256_permute2f128_ps(u2, u6, 0x31), _mm256_permute2f128_ps(u3, u7, 0x31)};
        for (int i = 0; i < 8; ++i) _mm256_storeu_ps(dst + (c0 + i) * rows + r0, out[i]);
      }
  }
#endif
  for (int64_t r = 0; r < rows; ++r)  // what the tiles left: the last rows, the last columns
    for (int64_t c = (r < r_done ? c_done : 0); c < cols; ++c)
      dst[c * rows + r] = scale * src[r * ld + c];
}

// ----------------------------------------------------------------------------------------------
// sin and cos of n values. float32: the argument reduced by pi/2 with fused multiply-adds and
// pi/2 in three float parts (the first product exact inside the FMA; the error stays ~1 ulp for
// any phase a band of up to 2^15 times a point reaches; without FMA, the reduction runs in
// double), then minimax polynomials on [-pi/4, pi/4] in float (error ~1 ulp; the loop
// vectorises): as accurate as torch.sin on the same float32 phase. A reduction by products
// rounded to float (the pi/2 parts of Cody and Waite without FMA) loses accuracy once the phase
// passes ~10^4. float64: the library's.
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
#if defined(__FMA__)
    float r = std::fma(-q, 1.5707963705062866f, v);
    r = std::fma(-q, -4.371138828673793e-08f, r);
    r = std::fma(-q, -1.7151245100058819e-15f, r);
#else
    const float r = static_cast<float>(
        (static_cast<double>(v) - static_cast<double>(q) * 1.5707963267948966) -
        static_cast<double>(q) * 6.123233995736766e-17);
#endif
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

// Run body(k, block, n0, n) over every model k and row block [n0, n0 + n) of its rows_of(k) points on the
// intra-op threads, handing tasks out one at a time, so a thread slowed down (a busy core) takes
// fewer of them instead of holding up the others. The backward hands them out last first
// (`reverse`): the outputs the forward wrote last are the likeliest still in cache (measured in
// docs/engine.md, "Chunks and task order").
template <typename F, typename R>
void for_each_task(int64_t K, const R& rows_of, int64_t blocks, const F& body,
                   bool reverse = false) {
  const int64_t count = K * blocks;
  auto run = [&](int64_t t) {
    if (reverse) t = count - 1 - t;
    const int64_t k = t / blocks, block = t % blocks;
    const int64_t N = rows_of(k), rows = (N + blocks - 1) / blocks, n0 = block * rows;
    // every task runs, an empty one (a model with fewer rows than blocks, or none) with n = 0:
    // the backward must still clear its share of the weight gradients
    body(k, block, std::min(n0, N), std::max<int64_t>(0, std::min(rows, N - n0)));
  };
  const int64_t tasks = std::min<int64_t>(count, at::get_num_threads());
  if (tasks <= 1) {
    at::AutoDispatchBelowADInplaceOrView guard;
    FlushDenormals ftz;
    for (int64_t t = 0; t < count; ++t) run(t);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, tasks, 1, [&](int64_t, int64_t) {
    // worker threads do not inherit the caller's autograd state: skip autograd dispatch here
    at::AutoDispatchBelowADInplaceOrView guard;
    FlushDenormals ftz;
    for (int64_t t = next.fetch_add(1); t < count; t = next.fetch_add(1)) run(t);
  });
}

}  // namespace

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

bool own_gemm_available() { return BATCHFIELD_OWN_GEMM != 0; }

// which micro-kernel this build has: "avx512", "avx2" or "" (none: at::mm)
std::string own_gemm_isa() { return BATCHFIELD_AVX512 ? "avx512" : BATCHFIELD_AVX2 ? "avx2" : ""; }

void set_own_gemm(bool on) { g_own_gemm.store(on); }

bool own_gemm_used() { return own_gemm_available() && g_own_gemm.load(); }

// ----------------------------------------------------------------------------------------------
// The engine.

namespace {

// The activations, by the codes Python's batchfield.engine.Activation gives them.
enum Activation : int64_t { kIdentity = 0, kRelu = 1, kSigmoid = 2 };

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

// One Fourier stage: the encoding of one input of the program (its points x [*, D]).
struct Stage {
  bool damped = false;  // per-point variances damp the bands (mip-NeRF's integrated encoding)
  int64_t D = 0, nd = 0;
  double f0 = 1.0;
  bool cosines = false;
  std::vector<int64_t> groups;  // band boundaries: 0 = groups[0] < ... < groups.back() = F
  int64_t first_piece = 0;      // the program piece of its points; its band groups follow
  int64_t dirs_offset = 0;      // where its f0 D_k^T starts in a task's [sum D nd] scratch
  int64_t per_band() const { return nd * (cosines ? 2 : 1); }
};

struct Program {
  int64_t K = 0, N = 0, P = 0, L = 0;
  // packed: the inputs are [rows, width], model k's rows first[k] .. first[k] + count[k] - 1
  // (segments in model order, no padding); else [K, N, width]
  bool packed = false;
  std::vector<int64_t> first, count;
  int64_t row0(int64_t k) const { return packed ? first[k] : k * N; }
  int64_t rows(int64_t k) const { return packed ? count[k] : N; }
  int64_t total_rows() const { return packed ? (K ? first[K - 1] + count[K - 1] : 0) : K * N; }
  // the shape of a per-point tensor of `width` columns
  std::vector<int64_t> shape(int64_t width) const {
    return packed ? std::vector<int64_t>{total_rows(), width}
                  : std::vector<int64_t>{K, N, width};
  }
  std::vector<int64_t> in_width;   // per input piece
  std::vector<int64_t> out_width;  // per layer
  std::vector<int64_t> in_total;   // per layer: sum of its sources' widths
  // with stages, input i is stage i's points, and the pieces are stage after stage its points
  // then its band groups; without, the pieces are the inputs
  std::vector<Stage> stages;
  bool staged() const { return !stages.empty(); }
  int64_t dirs_total() const {
    int64_t t = 0;
    for (const Stage& st : stages) t += st.D * st.nd;
    return t;
  }
};

int64_t source_width(const Program& p, int64_t s) {
  return s < p.P ? p.in_width[s] : p.out_width[s - p.P];
}

// The stages of a program over K models, one per input (points [K, N, D], or packed
// [rows, D]); none when `dirs` is empty.
std::vector<Stage> make_stages(const std::vector<Tensor>& dirs, const std::vector<Tensor>& inputs,
                               const std::vector<double>& f0, const std::vector<std::vector<int64_t>>& groups,
                               const std::vector<bool>& cosines,
                               const std::vector<c10::optional<Tensor>>& variances, int64_t K) {
  std::vector<Stage> stages;
  const size_t S = dirs.size();
  TORCH_CHECK(S > 0 || variances.empty(),
              "engine: variances without a stage (they damp the stage's bands)");
  TORCH_CHECK(f0.size() == S && groups.size() == S && cosines.size() == S &&
                  (variances.size() == S || (S == 0 && variances.empty())),
              "engine: one base frequency, band-group list, cosine flag and variance entry per "
              "stage (", S, " directions)");
  if (S == 0) return stages;
  TORCH_CHECK(inputs.size() == S, "engine: a program with stages reads one input per stage, got ",
              inputs.size(), " inputs for ", S, " stages");
  int64_t piece = 0, dirs_offset = 0;
  for (size_t i = 0; i < S; ++i) {
    Stage st;
    const Tensor& x = inputs[i];
    const Tensor& d = dirs[i];
    TORCH_CHECK(d.dim() == 3 && d.is_contiguous() && d.scalar_type() == x.scalar_type() &&
                    (x.dim() == 3 || x.dim() == 2) && d.size(0) == K && d.size(2) == x.size(-1),
                "engine: stage ", i, "'s directions must be a contiguous [K, nd, D] tensor of its "
                "points' dtype for points [K, N, D] or packed [rows, D], got ", d.sizes(), " for ",
                x.sizes());
    TORCH_CHECK(groups[i].size() >= 2 && groups[i][0] == 0,
                "engine: stage band groups start at 0");
    for (size_t g = 1; g < groups[i].size(); ++g)
      TORCH_CHECK(groups[i][g] > groups[i][g - 1], "engine: stage band groups must increase");
    st.D = d.size(2), st.nd = d.size(1), st.f0 = f0[i], st.cosines = cosines[i];
    st.groups = groups[i];
    st.first_piece = piece, st.dirs_offset = dirs_offset;
    piece += static_cast<int64_t>(st.groups.size());
    dirs_offset += st.D * st.nd;
    if (variances[i].has_value()) {
      const Tensor& v = *variances[i];
      TORCH_CHECK(v.is_cpu() && v.is_contiguous() && v.scalar_type() == x.scalar_type() &&
                      v.sizes() == x.sizes(),
                  "engine: the stage's variances must be a contiguous CPU tensor of the points' "
                  "shape and dtype, got ", v.sizes(), " for points ", x.sizes());
      st.damped = true;
    }
    stages.push_back(st);
  }
  return stages;
}

// counts: none (inputs [K, N, width]) or, packed, the rows of each model [K] (int64): inputs
// [sum counts, width], model k's rows after those of models 0 .. k-1.
Program check_program(const std::vector<Tensor>& inputs, const std::vector<Tensor>& weights,
                      const std::vector<c10::optional<Tensor>>& biases,
                      const std::vector<std::vector<int64_t>>& sources,
                      const std::vector<int64_t>& acts, const std::vector<Stage>& stages,
                      const c10::optional<Tensor>& counts) {
  Program p;
  TORCH_CHECK(!inputs.empty(), "engine: no input");
  TORCH_CHECK(!weights.empty(), "engine: no layer");
  p.packed = counts.has_value();
  if (p.packed) {
    const Tensor& c = *counts;
    TORCH_CHECK(c.dim() == 1 && c.scalar_type() == at::kLong && c.is_cpu() && c.is_contiguous() &&
                    c.size(0) == weights[0].size(0),
                "engine: counts must be a contiguous CPU int64 tensor [K] for weights of K = ",
                weights[0].size(0), " models, got ", c.sizes());
    p.K = c.size(0);
    const int64_t* n = c.data_ptr<int64_t>();
    int64_t total = 0;
    for (int64_t k = 0; k < p.K; ++k) {
      TORCH_CHECK(n[k] >= 0, "engine: counts[", k, "] = ", n[k], " is negative");
      p.first.push_back(total), p.count.push_back(n[k]), total += n[k];
    }
  }
  p.stages = stages;
  p.L = static_cast<int64_t>(weights.size());
  TORCH_CHECK(static_cast<int64_t>(biases.size()) == p.L &&
                  static_cast<int64_t>(sources.size()) == p.L &&
                  static_cast<int64_t>(acts.size()) == p.L,
              "engine: one bias, source list and activation per layer");
  const auto dtype = inputs[0].scalar_type();
  for (size_t i = 0; i < inputs.size(); ++i) {
    const Tensor& x = inputs[i];
    if (p.packed) {
      TORCH_CHECK(x.dim() == 2 && x.is_contiguous() && x.scalar_type() == dtype && x.is_cpu() &&
                      x.size(0) == p.total_rows(),
                  "engine: packed input ", i, " must be a contiguous CPU tensor [", p.total_rows(),
                  " = sum of counts, width], got ", x.sizes());
      p.in_width.push_back(x.size(1));
      continue;
    }
    TORCH_CHECK(x.dim() == 3 && x.is_contiguous() && x.scalar_type() == dtype && x.is_cpu(),
                "engine: input ", i, " must be a contiguous CPU tensor [K, N, width]");
    if (i == 0) p.K = x.size(0), p.N = x.size(1);
    TORCH_CHECK(x.size(0) == p.K && x.size(1) == p.N, "engine: input ", i, " is not [K, N, *]");
    p.in_width.push_back(x.size(2));
  }
  if (p.staged()) {  // the pieces: stage after stage, its points, then its band groups
    const std::vector<int64_t> raw = p.in_width;
    p.in_width.clear();
    for (size_t i = 0; i < p.stages.size(); ++i) {
      const Stage& st = p.stages[i];
      p.in_width.push_back(raw[i]);
      for (size_t g = 1; g < st.groups.size(); ++g)
        p.in_width.push_back((st.groups[g] - st.groups[g - 1]) * st.per_band());
    }
  }
  p.P = static_cast<int64_t>(p.in_width.size());
  for (int64_t l = 0; l < p.L; ++l) {
    const Tensor& w = weights[l];
    TORCH_CHECK(w.dim() == 3 && w.is_contiguous() && w.scalar_type() == dtype && w.size(0) == p.K,
                "engine: weight ", l, " must be a contiguous [K, out, in] tensor of the inputs' dtype");
    TORCH_CHECK(!sources[l].empty(), "engine: layer ", l, " reads nothing");
    int64_t total = 0;
    for (int64_t s : sources[l]) {
      TORCH_CHECK(s >= 0 && s < p.P + l, "engine: layer ", l, " reads source ", s,
                  " (inputs 0..", p.P - 1, ", then earlier layers)");
      total += source_width(p, s);
    }
    TORCH_CHECK(w.size(2) == total, "engine: weight ", l, " has ", w.size(2),
                " inputs, its sources give ", total);
    if (biases[l].has_value()) {
      const Tensor& b = *biases[l];
      TORCH_CHECK(b.dim() == 2 && b.is_contiguous() && b.size(0) == p.K && b.size(1) == w.size(1) &&
                      b.scalar_type() == dtype,
                  "engine: bias ", l, " must be a contiguous [K, out] tensor");
    }
    TORCH_CHECK(acts[l] >= kIdentity && acts[l] <= kSigmoid,
                "engine: activation codes are 0 (identity), 1 (ReLU), 2 (sigmoid)");
    p.out_width.push_back(w.size(1));
    p.in_total.push_back(total);
  }
  return p;
}

// The stage writes all its pieces, x first, side by side into one matrix E [n, width_E] per chunk
// of n rows: piece s in the columns [col[s], col[s + 1]); the last entry is width_E. A layer
// that reads consecutive pieces (x and the trunk's bands) reads them as one operand.
std::vector<int64_t> piece_columns(const Program& p) {
  std::vector<int64_t> col(p.P + 1, 0);
  for (int64_t s = 0; s < p.P; ++s) col[s + 1] = col[s] + p.in_width[s];
  return col;
}

// One operand of a layer: `count` of its sources read as one matrix of `width` columns, starting
// at source `first` (several only for consecutive stage pieces, which lie side by side in E).
struct Operand {
  int64_t first, count, width;
};

std::vector<std::vector<Operand>> layer_operands(const Program& p,
                                                 const std::vector<std::vector<int64_t>>& sources) {
  std::vector<std::vector<Operand>> ops(p.L);
  for (int64_t l = 0; l < p.L; ++l) {
    for (int64_t s : sources[l]) {
      auto& v = ops[l];
      if (p.staged() && s < p.P && !v.empty() && v.back().first < p.P &&
          v.back().first + v.back().count == s) {
        v.back().count += 1, v.back().width += p.in_width[s];
      } else {
        v.push_back({s, 1, source_width(p, s)});
      }
    }
  }
  return ops;
}

// P0 = x (f0 D^T) [n, nd] of the n rows of x [n, D].
template <typename T>
void stage_phase(const Stage& st, const T* x, const T* dirsT, int64_t n, T* phase) {
  gemm<T>(n, st.nd, st.D, x, st.D, 1, dirsT, st.nd, phase, st.nd, false);
}

// sin and cos of band l, 2^l P0, into s and c [count]. Each band is computed from the phase
// itself: 2^l P0 is exact (a power of two), so band l's error is that of one sin — a recursion
// from band to band (sin 2a = 2 sin a cos a) would double the error with every band.
template <typename T>
void band_sincos(const T* __restrict phase, int64_t count, int64_t l, T* __restrict s,
                 T* __restrict c) {
  const T scale = std::ldexp(T(1), static_cast<int>(l));
#pragma omp simd
  for (int64_t i = 0; i < count; ++i) s[i] = phase[i] * scale;
  sincos<T>(s, c, count);
}

// Where band l of the stage goes in a chunk: piece (as an offset into the pieces buffer), that
// piece's row width, and the band's first column within it.
struct BandPlace {
  int64_t offset, width, column;
};

std::vector<BandPlace> band_places(const Stage& st, const std::vector<int64_t>& col) {
  std::vector<BandPlace> places;
  for (size_t g = 0; g + 1 < st.groups.size(); ++g)
    for (int64_t l = st.groups[g]; l < st.groups[g + 1]; ++l)
      places.push_back(
          {col[st.first_piece + g + 1], col.back(), (l - st.groups[g]) * st.per_band()});
  return places;
}

// Rows of a chunk whose sines and cosines of every band stay in L1 together (s, c: [kBandRows, nd]).
constexpr int64_t kBandRows = 16;

// The stage's matrix E of a chunk of n rows: blocks of kBandRows rows, band after band (s, c:
// scratch [kBandRows, nd]; phase: [n, nd]).
template <typename T>
void stage_forward(const Stage& st, const T* x, const T* dirsT, int64_t n, T* pieces,
                   const std::vector<int64_t>& col, T* s, T* c, T* phase, const T* v = nullptr) {
  const int64_t nd = st.nd, F = st.groups.back(), width = col.back(), x0 = col[st.first_piece];
  const bool cosines = st.cosines;
  stage_phase(st, x, dirsT, n, phase);
  for (int64_t r = 0; r < n; ++r)
    for (int64_t j = 0; j < st.D; ++j) pieces[r * width + x0 + j] = x[r * st.D + j];
  const std::vector<BandPlace> places = band_places(st, col);
  // the damped stage: band 0's damping exp(-1/2 sum_i dirsT[i, j]^2 v_i) per point and direction,
  // then its 4th power band after band, in double (so the powers do not pile up float32 rounding)
  double* damp = st.damped ? scratch<double>(kDamp, kBandRows * nd) : nullptr;
  for (int64_t r0 = 0; r0 < n; r0 += kBandRows) {
    const int64_t rows = std::min(kBandRows, n - r0), count = rows * nd;
    if (damp != nullptr) {
      for (int64_t r = 0; r < rows; ++r)
        for (int64_t j = 0; j < nd; ++j) {
          double phase_var = 0.0;
          for (int64_t i = 0; i < st.D; ++i) {
            const double d = dirsT[i * nd + j];
            phase_var += d * d * static_cast<double>(v[(r0 + r) * st.D + i]);
          }
          damp[r * nd + j] = std::exp(-0.5 * phase_var);
        }
    }
    for (int64_t l = 0; l < F; ++l) {
      band_sincos(phase + r0 * nd, count, l, s, c);
      if (damp != nullptr) {
        for (int64_t i = 0; i < count; ++i) {
          s[i] = static_cast<T>(s[i] * damp[i]);
          c[i] = static_cast<T>(c[i] * damp[i]);
          const double d2 = damp[i] * damp[i];
          damp[i] = d2 * d2;
        }
      }
      const BandPlace& b = places[l];
      for (int64_t r = 0; r < rows; ++r) {
        T* __restrict dst = pieces + b.offset + (r0 + r) * b.width + b.column;
        std::memcpy(dst, s + r * nd, sizeof(T) * nd);
        if (cosines) std::memcpy(dst + nd, c + r * nd, sizeof(T) * nd);
      }
    }
  }
}

// dL/dP0 [n, nd] = sum_l 2^l (dL/dsin_l cos_l - dL/dcos_l sin_l) from the pieces' gradients.
template <typename T>
void stage_backward(const Stage& st, const T* x, const T* dirsT, int64_t n, const T* gpieces,
                    const std::vector<int64_t>& col, T* s, T* c, T* phase, T* gp0) {
  const int64_t nd = st.nd, F = st.groups.back();
  const bool cosines = st.cosines;
  stage_phase(st, x, dirsT, n, phase);
  const std::vector<BandPlace> places = band_places(st, col);
  std::fill(gp0, gp0 + n * nd, T(0));
  for (int64_t r0 = 0; r0 < n; r0 += kBandRows) {
    const int64_t rows = std::min(kBandRows, n - r0);
    for (int64_t l = 0; l < F; ++l) {
      band_sincos(phase + r0 * nd, rows * nd, l, s, c);
      const T scale = std::ldexp(T(1), static_cast<int>(l));
      const BandPlace& b = places[l];
      for (int64_t r = 0; r < rows; ++r) {
        const T* __restrict gs = gpieces + b.offset + (r0 + r) * b.width + b.column;
        const T* __restrict sr = s + r * nd;
        const T* __restrict cr = c + r * nd;
        T* __restrict acc = gp0 + (r0 + r) * nd;
        for (int64_t j = 0; j < nd; ++j) {
          acc[j] += scale * gs[j] * cr[j];
          if (cosines) acc[j] -= scale * gs[nd + j] * sr[j];
        }
      }
    }
  }
}

// y[r, c] = (accumulate ? y[r, c] : 0) + x[r, :] . w[c, :] (+ bias[c]) for outputs narrower than
// the micro-kernel's vectors (an occupancy head, a colour): dot products along the rows of x
// [n, d] and of the untransposed weight w [o, d] (row stride ldw).
template <typename T>
void narrow_product(int64_t n, int64_t o, int64_t d, const T* x, int64_t ldx, const T* w,
                    int64_t ldw, T* y, bool accumulate, const T* bias) {
  for (int64_t r = 0; r < n; ++r) {
    const T* __restrict xr = x + r * ldx;
    for (int64_t c = 0; c < o; ++c) {
      const T* __restrict wc = w + c * ldw;
      T z = T(0);
#pragma omp simd reduction(+ : z)
      for (int64_t i = 0; i < d; ++i) z += xr[i] * wc[i];
      T& out = y[r * o + c];
      out = (accumulate ? out : T(0)) + z + (bias ? bias[c] : T(0));
    }
  }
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

template <typename T>
void apply_sigmoid(T* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = T(1) / (T(1) + std::exp(-y[i]));
}

// g [rows, cols] *= the activation's derivative at its output y (0 identity, 1 ReLU, 2 sigmoid;
// y is not read, and may be null, for the identity), in place, and sum[c] += sum_r g[r, c] (the
// bias gradient): one pass over g, row by row.
template <typename T>
void activation_backward(T* __restrict g, const T* __restrict y, T* __restrict sum, int64_t rows,
                         int64_t cols, int64_t act) {
  for (int64_t r = 0; r < rows; ++r) {
    T* __restrict gr = g + r * cols;
    const T* __restrict yr = act != 0 ? y + r * cols : nullptr;
    if (act == kRelu) {
#pragma omp simd
      for (int64_t c = 0; c < cols; ++c) {
        const T v = yr[c] <= T(0) ? T(0) : gr[c];  // torch: a NaN output passes the gradient
        gr[c] = v;
        sum[c] += v;
      }
    } else if (act == kSigmoid) {
#pragma omp simd
      for (int64_t c = 0; c < cols; ++c) {
        const T v = gr[c] * (yr[c] * (T(1) - yr[c]));
        gr[c] = v;
        sum[c] += v;
      }
    } else {
#pragma omp simd
      for (int64_t c = 0; c < cols; ++c) sum[c] += gr[c];
    }
  }
}

// f0 D_k^T [D, nd] of model k for every stage, side by side (stage i's at its dirs_offset).
template <typename T>
T* stage_dirs_t(const Program& p, const std::vector<Tensor>& dirs, int64_t k) {
  if (!p.staged()) return nullptr;
  T* dt = scratch<T>(kDirsT, p.dirs_total());
  for (size_t i = 0; i < p.stages.size(); ++i) {
    const Stage& st = p.stages[i];
    transpose(dirs[i].data_ptr<T>() + k * st.nd * st.D, st.nd, st.D, st.D, dt + st.dirs_offset,
              static_cast<T>(st.f0));
  }
  return dt;
}

// The widest stage's nd (scratch sizes).
int64_t widest_stage(const Program& p) {
  int64_t nd = 0;
  for (const Stage& st : p.stages) nd = std::max(nd, st.nd);
  return nd;
}

}  // namespace

// The layer outputs [K, N, out_l]: every layer's when `save` (the backward reads them), else only
// those of the layers in `returned` (the others stay in per-thread scratch, one chunk at a time,
// so inference memory does not grow with the hidden layers). Layers not produced are empty.
std::vector<Tensor> chain_forward(const std::vector<Tensor>& inputs, const std::vector<Tensor>& weights,
                                  const std::vector<c10::optional<Tensor>>& biases,
                                  const std::vector<std::vector<int64_t>>& sources,
                                  const std::vector<int64_t>& acts,
                                  const std::vector<int64_t>& returned, bool save,
                                  const std::vector<Tensor>& dirs, const std::vector<double>& f0,
                                  const std::vector<std::vector<int64_t>>& groups,
                                  const std::vector<bool>& cosines,
                                  const std::vector<c10::optional<Tensor>>& variances,
                                  const c10::optional<Tensor>& counts) {
  TORCH_CHECK(!weights.empty(), "engine: no layer");
  const std::vector<Stage> stages =
      make_stages(dirs, inputs, f0, groups, cosines, variances, weights[0].size(0));
  const Program p = check_program(inputs, weights, biases, sources, acts, stages, counts);
  std::vector<bool> full(p.L, save);
  for (int64_t j : returned) {
    TORCH_CHECK(j >= 0 && j < p.L, "engine: returned layer ", j, " out of range");
    full[j] = true;
  }
  const std::vector<int64_t> pcol = piece_columns(p);
  const auto operands = layer_operands(p, sources);
  // a stored sigmoid layer that no later layer reads (a colour output) gets its sigmoid in one
  // vectorised pass over the whole output at the end
  std::vector<bool> deferred(p.L, false);
  for (int64_t l = 0; l < p.L; ++l) deferred[l] = acts[l] == kSigmoid && full[l];
  for (int64_t l = 0; l < p.L; ++l)
    for (int64_t s : sources[l])
      if (s >= p.P) deferred[s - p.P] = false;
  std::vector<Tensor> outs;
  for (int64_t l = 0; l < p.L; ++l)
    outs.push_back(full[l] ? pooled_empty(p.shape(p.out_width[l]), inputs[0].options())
                           : at::empty({0}, inputs[0].options()));
  AT_DISPATCH_FLOATING_TYPES(inputs[0].scalar_type(), "engine_forward", [&] {
    using T = scalar_t;
    const int64_t chunk_rows = chunk_rows_for(p.in_total, p.out_width, sizeof(T));
    const auto rows_of = [&](int64_t k) { return p.rows(k); };
    const int64_t blocks = row_blocks(p.K, p.K ? p.total_rows() / p.K : 0);
    for_each_task(p.K, rows_of, blocks, [&](int64_t k, int64_t, int64_t n0, int64_t n) {
      if (n == 0) return;
      // the weights transposed once per task: [in_l, out_l], contiguous along the outputs
      int64_t total = 0;
      std::vector<int64_t> off(p.L);
      for (int64_t l = 0; l < p.L; ++l) off[l] = total, total += p.in_total[l] * p.out_width[l];
      T* wt = scratch<T>(kWeightsT, total);
      for (int64_t l = 0; l < p.L; ++l) {
        const T* w = weights[l].data_ptr<T>() + k * p.out_width[l] * p.in_total[l];
        transpose(w, p.out_width[l], p.in_total[l], p.in_total[l], wt + off[l]);
      }
      const T* dirsT = stage_dirs_t<T>(p, dirs, k);
      const int64_t wide = widest_stage(p);
      for_each_chunk(n, chunk_rows, [&](int64_t c0, int64_t m) {
        const int64_t row0 = n0 + c0;
        T* E = p.staged() ? scratch<T>(kPieces, m * pcol.back()) : nullptr;
        for (size_t i = 0; i < p.stages.size(); ++i) {
          const Stage& st = p.stages[i];
          const int64_t at = (p.row0(k) + row0) * st.D;
          stage_forward<T>(st, inputs[i].data_ptr<T>() + at, dirsT + st.dirs_offset, m, E, pcol,
                           scratch<T>(kSin, kBandRows * wide), scratch<T>(kCos, kBandRows * wide),
                           scratch<T>(kPhase, m * wide),
                           st.damped ? variances[i]->data_ptr<T>() + at : nullptr);
        }
        std::vector<int64_t> loff(p.L, 0);
        int64_t ltotal = 0;
        for (int64_t l = 0; l < p.L; ++l)
          if (!full[l]) loff[l] = ltotal, ltotal += m * p.out_width[l];
        T* local = ltotal ? scratch<T>(kLayerOut, ltotal) : nullptr;
        auto out_of = [&](int64_t l) -> T* {
          return full[l] ? outs[l].data_ptr<T>() + (p.row0(k) + row0) * p.out_width[l]
                         : local + loff[l];
        };
        auto operand_of = [&](int64_t s, int64_t& ld) -> const T* {
          if (s >= p.P) return ld = p.out_width[s - p.P], out_of(s - p.P);
          if (p.staged()) return ld = pcol.back(), E + pcol[s];
          return ld = p.in_width[s], inputs[s].data_ptr<T>() + (p.row0(k) + row0) * p.in_width[s];
        };
        for (int64_t l = 0; l < p.L; ++l) {
          const int64_t o = p.out_width[l];
          T* y = out_of(l);
          const T* b = biases[l].has_value() ? biases[l]->data_ptr<T>() + k * o : nullptr;
          int64_t col = 0;
          const auto& ops = operands[l];
          const size_t last = ops.size() - 1;
          for (size_t i = 0; i <= last; ++i) {
            const int64_t d = ops[i].width;
            int64_t ld = 0;
            const T* a = operand_of(ops[i].first, ld);
            if (o <= 4 && acts[l] != kRelu) {  // a head: dot products beat a mostly masked tile
              narrow_product(m, o, d, a, ld, weights[l].data_ptr<T>() + k * o * p.in_total[l] + col,
                             p.in_total[l], y, i > 0, i == last ? b : nullptr);
            } else {
              gemm(m, o, d, a, ld, int64_t(1), wt + off[l] + col * o, o, y, o, i > 0,
                   i == last ? b : nullptr, i == last && acts[l] == kRelu);
            }
            col += d;
          }
          if (acts[l] == kSigmoid && !deferred[l]) apply_sigmoid(y, m * o);
        }
      });
    });
  });
  for (int64_t l = 0; l < p.L; ++l)
    if (deferred[l]) {
      at::AutoDispatchBelowADInplaceOrView guard;
      outs[l].sigmoid_();
    }
  return outs;
}

// Gradients of every input piece (empty where not needed), every weight, every bias (empty where
// the layer has none) and, last, each stage's directions (empty unless need_dirs), given the
// gradients of some layer outputs (None: zero) and the saved outputs of chain_forward.
std::vector<Tensor> chain_backward(const std::vector<c10::optional<Tensor>>& grad_outs,
                                   const std::vector<Tensor>& inputs, const std::vector<Tensor>& weights,
                                   const std::vector<c10::optional<Tensor>>& biases,
                                   const std::vector<std::vector<int64_t>>& sources,
                                   const std::vector<int64_t>& acts, const std::vector<Tensor>& outs,
                                   const std::vector<bool>& input_grad,
                                   const std::vector<Tensor>& dirs, const std::vector<double>& f0,
                                   const std::vector<std::vector<int64_t>>& groups,
                                   const std::vector<bool>& cosines,
                                   const std::vector<bool>& need_dirs,
                                   const std::vector<c10::optional<Tensor>>& variances,
                                   const c10::optional<Tensor>& counts) {
  TORCH_CHECK(!weights.empty(), "engine backward: no layer");
  const std::vector<Stage> stages =
      make_stages(dirs, inputs, f0, groups, cosines, variances, weights[0].size(0));
  TORCH_CHECK(need_dirs.size() == stages.size(),
              "engine backward: one need_directions flag per stage");
  bool any_dirs = false;
  for (size_t i = 0; i < stages.size(); ++i) {
    TORCH_CHECK(!(need_dirs[i] && stages[i].damped),
                "engine backward: the directions of a damped (integrated) stage get no gradient");
    any_dirs = any_dirs || need_dirs[i];
  }
  const Program p = check_program(inputs, weights, biases, sources, acts, stages, counts);
  const int64_t n_in = static_cast<int64_t>(inputs.size());
  TORCH_CHECK(static_cast<int64_t>(grad_outs.size()) == p.L && static_cast<int64_t>(outs.size()) == p.L &&
                  static_cast<int64_t>(input_grad.size()) == n_in,
              "engine backward: one gradient and one saved output per layer, one flag per input");
  std::vector<bool> read(p.L, false);  // outputs the backward reads: sources of later layers
  for (int64_t l = 0; l < p.L; ++l)
    for (int64_t s : sources[l])
      if (s >= p.P) read[s - p.P] = true;
  for (int64_t l = 0; l < p.L; ++l) {
    // an identity layer that no layer reads needs no saved output (an empty tensor may stand in)
    const bool needed = read[l] || acts[l] != kIdentity;
    TORCH_CHECK((!needed && outs[l].numel() == 0) ||
                    (outs[l].is_contiguous() &&
                     outs[l].sizes() == at::IntArrayRef(p.shape(p.out_width[l]))),
                "engine backward: saved output ", l, " has the wrong shape");
    if (grad_outs[l].has_value())
      TORCH_CHECK(grad_outs[l]->is_contiguous() &&
                      grad_outs[l]->sizes() == at::IntArrayRef(p.shape(p.out_width[l])),
                  "engine backward: gradient ", l, " has the wrong shape");
  }
  const auto opts = inputs[0].options();
  std::vector<Tensor> result;
  for (int64_t i = 0; i < n_in; ++i)
    result.push_back(input_grad[i] ? at::zeros(p.shape(p.in_width[i]), opts) : at::empty({0}, opts));
  // row blocks of one model run on different threads: each writes its own weight-gradient rows
  const int64_t blocks = row_blocks(p.K, p.K ? p.total_rows() / p.K : 0);
  const auto rows_of = [&](int64_t k) { return p.rows(k); };
  std::vector<Tensor> dw, db;
  for (int64_t l = 0; l < p.L; ++l) {
    // pooled, as the forward's outputs: fresh gradient buffers would page-fault every step
    dw.push_back(pooled_empty({blocks, p.K, p.out_width[l], p.in_total[l]}, opts));
    db.push_back(pooled_empty({blocks, p.K, p.out_width[l]}, opts));
  }
  const std::vector<int64_t> pcol = piece_columns(p);
  const auto operands = layer_operands(p, sources);
  std::vector<Tensor> ddirs;  // per stage: [blocks, K, nd, D] where its directions need one
  for (size_t i = 0; i < p.stages.size(); ++i)
    ddirs.push_back(need_dirs[i]
                        ? at::zeros({blocks, p.K, p.stages[i].nd, p.stages[i].D}, opts)
                        : at::empty({0}, opts));
  AT_DISPATCH_FLOATING_TYPES(inputs[0].scalar_type(), "engine_backward", [&] {
    using T = scalar_t;
    const int64_t chunk_rows = chunk_rows_for(p.in_total, p.out_width, sizeof(T));
    for_each_task(p.K, rows_of, blocks, [&](int64_t k, int64_t block, int64_t n0, int64_t n) {
      if (n == 0) {  // no rows: this task's share of every gradient is zero
        for (int64_t l = 0; l < p.L; ++l) {
          const int64_t o = p.out_width[l], in = p.in_total[l];
          T* dwl = dw[l].data_ptr<T>() + (block * p.K + k) * o * in;
          T* dbl = db[l].data_ptr<T>() + (block * p.K + k) * o;
          std::fill(dwl, dwl + o * in, T(0));
          std::fill(dbl, dbl + o, T(0));
        }
        return;  // (the directions' gradients start at zero)
      }
      const T* dirsT = stage_dirs_t<T>(p, dirs, k);
      T* gdT = any_dirs ? scratch<T>(kDirsGradT, p.dirs_total()) : nullptr;
      const int64_t wide = widest_stage(p);
      for_each_chunk(n, chunk_rows, [&](int64_t c0, int64_t m) {
        const int64_t row0 = n0 + c0;
        const bool acc = c0 > 0;  // later chunks add to the first chunk's weight gradients
        T* E = p.staged() ? scratch<T>(kPieces, m * pcol.back()) : nullptr;
        T* gE = any_dirs ? scratch<T>(kPieceGrads, m * pcol.back()) : nullptr;
        auto points = [&](size_t i) {  // stage i's points of this chunk
          return inputs[i].data_ptr<T>() + (p.row0(k) + row0) * p.stages[i].D;
        };
        for (size_t i = 0; i < p.stages.size(); ++i) {
          const Stage& st = p.stages[i];
          stage_forward<T>(st, points(i), dirsT + st.dirs_offset, m, E, pcol,
                           scratch<T>(kSin, kBandRows * wide), scratch<T>(kCos, kBandRows * wide),
                           scratch<T>(kPhase, m * wide),
                           st.damped ? variances[i]->data_ptr<T>() + (p.row0(k) + row0) * st.D
                                     : nullptr);
        }
        if (gE) std::fill(gE, gE + m * pcol.back(), T(0));
        std::vector<int64_t> goff(p.L);
        int64_t total = 0;
        for (int64_t l = 0; l < p.L; ++l) goff[l] = total, total += m * p.out_width[l];
        T* g = scratch<T>(kGrads, total);
        // a layer's gradient holds something once its grad_out is copied in or a later layer has
        // written into it; the first write of a later layer then needs no zeroed buffer
        std::vector<char> written(p.L, 0);
        for (int64_t l = 0; l < p.L; ++l) {
          if (!grad_outs[l].has_value()) continue;
          std::memcpy(g + goff[l], grad_outs[l]->data_ptr<T>() + (p.row0(k) + row0) * p.out_width[l],
                      sizeof(T) * m * p.out_width[l]);
          written[l] = 1;
        }
        auto operand_of = [&](int64_t s, int64_t& ld) -> const T* {
          if (s >= p.P)
            return ld = p.out_width[s - p.P],
                   outs[s - p.P].data_ptr<T>() + (p.row0(k) + row0) * p.out_width[s - p.P];
          if (p.staged()) return ld = pcol.back(), E + pcol[s];
          return ld = p.in_width[s], inputs[s].data_ptr<T>() + (p.row0(k) + row0) * p.in_width[s];
        };
        auto grad_of = [&](int64_t s, int64_t& ld) -> T* {  // where a source's gradient goes
          if (s >= p.P) return ld = p.out_width[s - p.P], g + goff[s - p.P];
          if (p.staged()) return ld = pcol.back(), gE ? gE + pcol[s] : nullptr;
          return ld = p.in_width[s],
                 input_grad[s] ? result[s].data_ptr<T>() + (p.row0(k) + row0) * p.in_width[s]
                               : nullptr;
        };
        for (int64_t l = p.L - 1; l >= 0; --l) {
          const int64_t o = p.out_width[l], in = p.in_total[l];
          T* gl = g + goff[l];
          if (!written[l]) std::fill(gl, gl + m * o, T(0));  // no gradient reaches this layer
          T* dbl = db[l].data_ptr<T>() + (block * p.K + k) * o;
          if (!acc) std::fill(dbl, dbl + o, T(0));
          activation_backward(gl,
                              acts[l] != kIdentity ? outs[l].data_ptr<T>() + (p.row0(k) + row0) * o : nullptr,
                              dbl, m, o, acts[l]);
          T* dwl = dw[l].data_ptr<T>() + (block * p.K + k) * o * in;
          const T* w = weights[l].data_ptr<T>() + k * o * in;
          int64_t col = 0;
          for (const Operand& op : operands[l]) {
            const int64_t d = op.width;
            int64_t ld = 0, ldg = 0;
            const T* a = operand_of(op.first, ld);  // (sets ld: not inside the call's arguments)
            // dW[:, col:col+d] (+)= g^T x   ([o, m] x [m, d])
            gemm(o, d, m, gl, int64_t(1), o, a, ld, dwl + col, in, acc);
            // d source += g W[:, col:col+d]   ([m, o] x [o, d])
            T* gx = grad_of(op.first, ldg);
            const bool layer_source = op.first >= p.P;
            const bool add = !layer_source || written[op.first - p.P];
            if (gx != nullptr) gemm(m, d, o, gl, o, int64_t(1), w + col, in, gx, ldg, add);
            if (layer_source) written[op.first - p.P] = 1;
            col += d;
          }
        }
        for (size_t i = 0; i < p.stages.size(); ++i) {
          if (!need_dirs[i]) continue;
          const Stage& st = p.stages[i];
          T* gp0 = scratch<T>(kPhaseGrad, m * wide);
          stage_backward<T>(st, points(i), dirsT + st.dirs_offset, m, gE, pcol,
                            scratch<T>(kSin, kBandRows * wide), scratch<T>(kCos, kBandRows * wide),
                            scratch<T>(kPhase, m * wide), gp0);
          // d(f0 D^T) (+)= x^T dL/dP0   ([D, m] x [m, nd])
          gemm(st.D, st.nd, m, points(i), int64_t(1), st.D, gp0, st.nd, gdT + st.dirs_offset,
               st.nd, acc);
        }
      });
      for (size_t i = 0; i < p.stages.size(); ++i) {
        if (!need_dirs[i]) continue;
        const Stage& st = p.stages[i];  // dD_k = f0 (d(f0 D^T))^T
        transpose(gdT + st.dirs_offset, st.D, st.nd, st.nd,
                  ddirs[i].data_ptr<T>() + (block * p.K + k) * st.nd * st.D,
                  static_cast<T>(st.f0));
      }
    }, /*reverse=*/true);
  });
  for (int64_t l = 0; l < p.L; ++l) result.push_back(blocks == 1 ? dw[l][0] : dw[l].sum(0));
  for (int64_t l = 0; l < p.L; ++l)
    result.push_back(biases[l].has_value() ? (blocks == 1 ? db[l][0] : db[l].sum(0)) : at::empty({0}, opts));
  for (size_t i = 0; i < p.stages.size(); ++i)
    result.push_back(need_dirs[i] ? (blocks == 1 ? ddirs[i][0] : ddirs[i].sum(0))
                                  : at::empty({0}, opts));
  return result;
}

// ----------------------------------------------------------------------------------------------
// The optimiser: Adam(W) of BatchedAdamW in one pass over each selected slot's row of every
// parameter, the same operations in the same order and precision as its torch sequence
//   p *= f0 (AdamW) | g' = g + p * wd (Adam);  m = lerp(m, g', 1 - b1);  v = v * b2 + (1 - b2) g' g';
//   p += (m * f1) / (sqrt(v) / f2 + eps)
// with f0 = 1 - lr wd, f1 = -lr / (1 - b1^t), f2 = sqrt(1 - b2^t) per slot. Every operation is a
// correctly rounded IEEE operation except lerp and addcmul, which torch's CPU kernels compute with
// one fused multiply-add each (lerp: fma(w, g - m, m); addcmul: fma(c t1, t2, self)); nothing here
// may be contracted into an FMA that torch does not use, so this
// region is compiled without contraction. BatchedAdamW checks once per process and setting that
// the result is bit-identical to its torch sequence before it uses this.
#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif
namespace {

// Pass 1 over one slot's row: p *= f0 (AdamW) or g' = g + p wd (Adam), m = lerp(m, g', w),
// v = v b2 + c2 g' g', and r = v with every zero replaced by one: the input of torch's sqrt.
// torch's CPU sqrt is several times slower on zeros than on other values (a tenth to a third of
// the second moments are zero in a typical step: dead units, cells without points), and the
// square root of zero is zero in every implementation, so zeros are given a value that is quick
// to take the root of and put back in pass 2.
template <typename T>
void adam_moments(T* __restrict p, const T* __restrict g, T* __restrict m, T* __restrict v,
                  T* __restrict r, int64_t n, T f0, T wd, T w, T b2, T c2, bool decoupled) {
  const bool small = std::abs(w) < T(0.5);
  const T one_minus_w = T(1) - w;
  for (int64_t i = 0; i < n; ++i) {
    const T pi = p[i];
    T gi = g[i];
    if (decoupled) {
      p[i] = pi * f0;
    } else {
      gi = std::fma(pi, wd, gi);  // torch's addcmul(g, p, wd): one fused multiply-add
    }
    const T d = gi - m[i];
    m[i] = small ? std::fma(w, d, m[i]) : std::fma(-d, one_minus_w, gi);  // torch's lerp
    const T vi = v[i] * b2;
    const T vn = std::fma(c2 * gi, gi, vi);  // torch's addcmul(v, g, g, c2): fma(c2 g, g, v)
    v[i] = vn;
    r[i] = vn == T(0) ? T(1) : vn;
  }
}

// Pass 2 over one slot's row, given s = sqrt(r) (torch's own sqrt, see adam_step), and sqrt(v) =
// 0 where v = 0: p += (m f1) / (sqrt(v) / f2 + eps).
template <typename T>
void adam_apply(T* __restrict p, const T* __restrict m, const T* __restrict v,
                const T* __restrict s, int64_t n, T f1, T f2, T eps) {
  for (int64_t i = 0; i < n; ++i) {
    const T root = v[i] == T(0) ? v[i] : s[i];  // sqrt(+-0) = +-0
    T denom = root / f2;
    denom = denom + eps;
    const T update = (m[i] * f1) / denom;
    p[i] = p[i] + update;
  }
}

}  // namespace

// Update the slots `slots` of every parameter in place; factors: [4, len(slots)] (f0, f1, f2, wd)
// in the parameters' dtype. Two fused passes per row; between them the square roots of the
// second moments come from torch's own sqrt (on this CPU build it is not correctly rounded, so no
// other square root would give torch's bits).
void adam_step(const std::vector<Tensor>& params, const std::vector<Tensor>& grads,
               const std::vector<Tensor>& exp_avg, const std::vector<Tensor>& exp_avg_sq,
               const std::vector<int64_t>& slots, const Tensor& factors, double beta1, double beta2,
               double eps, bool decoupled) {
  const size_t np = params.size();
  TORCH_CHECK(grads.size() == np && exp_avg.size() == np && exp_avg_sq.size() == np,
              "adam_step: one gradient and two moments per parameter");
  const int64_t ns = static_cast<int64_t>(slots.size());
  TORCH_CHECK(factors.dim() == 2 && factors.size(0) == 4 && factors.size(1) == ns &&
                  factors.is_contiguous(),
              "adam_step: factors must be a contiguous [4, len(slots)] tensor");
  for (size_t j = 0; j < np; ++j) {
    for (const Tensor* t : {&params[j], &grads[j], &exp_avg[j], &exp_avg_sq[j]}) {
      TORCH_CHECK(t->is_cpu() && t->is_contiguous() && t->scalar_type() == factors.scalar_type() &&
                      t->sizes() == params[j].sizes(),
                  "adam_step: parameter ", j, ": every tensor must be contiguous, on the CPU, of "
                  "the parameter's shape and the factors' dtype");
    }
    for (int64_t s : slots)
      TORCH_CHECK(s >= 0 && s < params[j].size(0), "adam_step: slot ", s, " out of range");
  }
  if (ns == 0 || np == 0) return;
  // Work items: pieces of at most kBlock elements of one parameter, made of the selected rows
  // (runs of consecutive selected slots merged, long runs cut), so that both passes and torch's
  // sqrt between them run on data in cache (one read and one write of each tensor per step), with
  // one sqrt call per piece however small the rows are (a bias row is a few elements; one call per
  // row cost more than the arithmetic).
  constexpr int64_t kBlock = 16384;
  struct Segment {
    int64_t begin, n, q;  // first element, length (inside slot q's row), position of the slot
  };
  struct Piece {
    int64_t j;
    std::vector<Segment> segments;
    int64_t size;
  };
  std::vector<Piece> pieces;
  for (size_t j = 0; j < np; ++j) {
    const int64_t row = params[j].numel() / params[j].size(0);
    if (row == 0) continue;
    Piece piece{static_cast<int64_t>(j), {}, 0};
    for (int64_t q = 0; q < ns; ++q) {
      for (int64_t a = slots[q] * row, stop = a + row; a < stop;) {
        const int64_t n = std::min(stop - a, kBlock - piece.size);
        piece.segments.push_back({a, n, q});
        piece.size += n;
        a += n;
        if (piece.size == kBlock) {
          pieces.push_back(std::move(piece));
          piece = Piece{static_cast<int64_t>(j), {}, 0};
        }
      }
    }
    if (piece.size > 0) pieces.push_back(std::move(piece));
  }
  AT_DISPATCH_FLOATING_TYPES(factors.scalar_type(), "adam_step", [&] {
    using T = scalar_t;
    const T* f = factors.data_ptr<T>();
    const T w = static_cast<T>(1.0 - beta1), b2 = static_cast<T>(beta2);
    const T c2 = static_cast<T>(1.0 - beta2), e = static_cast<T>(eps);
    const auto opts = factors.options();
    at::parallel_for(0, static_cast<int64_t>(pieces.size()), 1, [&](int64_t t0, int64_t t1) {
      at::AutoDispatchBelowADInplaceOrView guard;
      T* root = scratch<T>(kAdamRoots, kBlock);
      for (int64_t t = t0; t < t1; ++t) {
        const Piece& pc = pieces[t];
        const int64_t j = pc.j;
        T* P = params[j].data_ptr<T>();
        const T* G = grads[j].data_ptr<T>();
        T* M = exp_avg[j].data_ptr<T>();
        T* V = exp_avg_sq[j].data_ptr<T>();
        int64_t o = 0;
        for (const Segment& sg : pc.segments) {
          adam_moments<T>(P + sg.begin, G + sg.begin, M + sg.begin, V + sg.begin, root + o, sg.n,
                          f[sg.q], f[3 * ns + sg.q], w, b2, c2, decoupled);
          o += sg.n;
        }
        Tensor rt = at::from_blob(root, {pc.size}, opts);
        at::sqrt_out(rt, rt);
        o = 0;
        for (const Segment& sg : pc.segments) {
          adam_apply<T>(P + sg.begin, M + sg.begin, V + sg.begin, root + o, sg.n, f[ns + sg.q],
                        f[2 * ns + sg.q], e);
          o += sg.n;
        }
      }
    });
  });
}
#if defined(__clang__)
#pragma clang fp contract(on)
#elif defined(__GNUC__)
#pragma GCC pop_options
#endif

namespace {
// Whether x[0, n) holds no inf and no NaN: an element is one exactly when all its exponent bits
// are set; an OR over a bit test vectorises (a float sum would not, and could overflow).
template <typename T>
bool all_finite(const T* x, int64_t n) {
  using U = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  constexpr U mask = sizeof(T) == 4 ? U(0x7f800000u) : U(0x7ff0000000000000ull);
  const U* u = reinterpret_cast<const U*>(x);
  U bad = 0;
  for (int64_t i = 0; i < n; ++i) bad |= U((u[i] & mask) == mask);
  return bad == 0;
}
}  // namespace

// Which of the slots `slots` have only finite gradients in every tensor of `grads` ([capacity,
// ...] each, contiguous): one read-only pass, a bool per slot.
std::vector<bool> finite_slots(const std::vector<Tensor>& grads, const std::vector<int64_t>& slots) {
  const int64_t ns = static_cast<int64_t>(slots.size());
  std::vector<char> ok(ns, 1);
  for (const Tensor& g : grads) {
    TORCH_CHECK(g.is_cpu() && g.is_contiguous() && g.dim() >= 1,
                "finite_slots: gradients must be contiguous CPU tensors [capacity, ...]");
    for (int64_t s : slots)
      TORCH_CHECK(s >= 0 && s < g.size(0), "finite_slots: slot ", s, " out of range");
  }
  AT_DISPATCH_FLOATING_TYPES(grads.empty() ? at::kFloat : grads[0].scalar_type(), "finite_slots", [&] {
    using T = scalar_t;
    for (const Tensor& g : grads)
      TORCH_CHECK(g.scalar_type() == grads[0].scalar_type(), "finite_slots: dtypes differ");
    at::parallel_for(0, ns, 1, [&](int64_t q0, int64_t q1) {
      for (int64_t q = q0; q < q1; ++q) {
        bool good = true;
        for (const Tensor& g : grads) {
          const int64_t row = g.numel() / g.size(0);
          const T* x = g.data_ptr<T>() + slots[q] * row;
          good = good && all_finite(x, row);
        }
        ok[q] = good;
      }
    });
  });
  return std::vector<bool>(ok.begin(), ok.end());
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // Python calls these by keyword (batchfield/engine.py): the names are the contract
  m.def("chain_forward", &chain_forward, "the engine's forward: the layer outputs of a program",
        py::arg("inputs"), py::arg("weights"), py::arg("biases"), py::arg("sources"),
        py::arg("activations"), py::arg("returned"), py::arg("save"), py::arg("directions"),
        py::arg("base_frequency"), py::arg("groups"), py::arg("cosines"), py::arg("variances"),
        py::arg("counts"));
  m.def("chain_backward", &chain_backward,
        "the engine's backward: input, weight, bias and stage-direction gradients",
        py::arg("grad_outputs"), py::arg("inputs"), py::arg("weights"), py::arg("biases"),
        py::arg("sources"), py::arg("activations"), py::arg("outputs"), py::arg("input_grad"),
        py::arg("directions"), py::arg("base_frequency"), py::arg("groups"), py::arg("cosines"),
        py::arg("need_directions"), py::arg("variances"), py::arg("counts"));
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
  m.def("chunk_rows", &chunk_rows_for,
        "the chunk height for layers of these input and output widths and element size in bytes",
        py::arg("in_widths"), py::arg("out_widths"), py::arg("element_size"));
  m.def("l2_bytes", &l2_bytes, "one core's L2 cache in bytes, as the engine sizes its chunks");
  m.def("adam_step", &adam_step,
        "Adam(W) of BatchedAdamW on the selected slots of every parameter, in place");
  m.def("finite_slots", &finite_slots, "per slot: are all its gradients finite");
  m.def("own_gemm_available", &own_gemm_available,
        "whether this build has a float32 micro-kernel (AVX-512, or AVX2 + FMA)");
  m.def("own_gemm_isa", &own_gemm_isa, "the micro-kernel's instruction set: avx512, avx2 or ''");
  m.def("set_own_gemm", &set_own_gemm,
        "float32 products: the micro-kernel (true, the default) or at::mm (false)");
  m.def("own_gemm_used", &own_gemm_used, "whether float32 products run in the micro-kernel");
  m.def("pool_info", &pool_info,
        "(entries, free entries, bytes) of the pool of reused output buffers");
  m.def("in_pool", &in_pool, "whether a tensor lives in one of the pool's buffers");
  m.def("release_pool", &release_pool,
        "frees the pooled output buffers that nothing refers to; returns the bytes freed");
  m.def("pool_capacity", []() { return static_cast<int64_t>(kPoolMax); },
        "at most this many buffers are pooled");
}
