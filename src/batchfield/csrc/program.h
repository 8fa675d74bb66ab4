// The program: its layers, their sources and activations, checked against the tensors it is given; per-layer helpers of the forward and the backward.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "stage.h"

namespace {

// The activations, by the codes Python's batchfield.engine.Activation gives them.
enum Activation : int64_t { kIdentity = 0, kRelu = 1, kSigmoid = 2 };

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
