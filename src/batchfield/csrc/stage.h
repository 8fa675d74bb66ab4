// The Fourier stage: an input's encoding computed from its points, forward and backward.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "kernels.h"

namespace {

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

}  // namespace
