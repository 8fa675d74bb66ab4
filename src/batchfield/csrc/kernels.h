// The register-tiled float32 micro-kernel (one template over the AVX-512 and AVX2 traits), the product every layer is made of, transposes, and sin / cos.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "common.h"

namespace {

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
