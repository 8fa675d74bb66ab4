// The engine's forward and backward over a program (the functions Python calls).
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "pool.h"
#include "program.h"
#include "tasks.h"

// Raw pointers to the data of tensors (nullptr for an absent or empty one), taken once per call:
// data_ptr<T>() checks the dtype and the storage every time, and the tasks ask thousands of times.
template <typename T>
std::vector<T*> data_of(const std::vector<Tensor>& ts) {
  std::vector<T*> out;
  for (const Tensor& t : ts) out.push_back(t.numel() ? t.data_ptr<T>() : nullptr);
  return out;
}

template <typename T>
std::vector<T*> data_of(const std::vector<c10::optional<Tensor>>& ts) {
  std::vector<T*> out;
  for (const auto& t : ts) out.push_back(t.has_value() && t->numel() ? t->data_ptr<T>() : nullptr);
  return out;
}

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
    const auto Wp = data_of<T>(weights), Xp = data_of<T>(inputs), Op = data_of<T>(outs);
    const auto Bp = data_of<T>(biases), Vp = data_of<T>(variances);
    const int64_t chunk_rows = chunk_rows_for(p.in_total, p.out_width, sizeof(T));
    const auto rows_of = [&](int64_t k) { return p.rows(k); };
    const int64_t blocks = row_blocks(p.K, p.K ? p.total_rows() / p.K : 0);
    for_each_task(p.K, rows_of, blocks, [&](int64_t k, int64_t, int64_t n0, int64_t n,
                                            int64_t k_next) {
      if (n == 0) return;
      // the weights transposed once per task: [in_l, out_l], contiguous along the outputs
      int64_t total = 0;
      std::vector<int64_t> off(p.L);
      for (int64_t l = 0; l < p.L; ++l) off[l] = total, total += p.in_total[l] * p.out_width[l];
      T* wt = scratch<T>(kWeightsT, total);
      for (int64_t l = 0; l < p.L; ++l) {
        const T* w = Wp[l] + k * p.out_width[l] * p.in_total[l];
        transpose(w, p.out_width[l], p.in_total[l], p.in_total[l], wt + off[l]);
      }
      if (k_next >= 0 && p.rows(k_next) > 0)  // the next task's weights, while this one computes
        for (int64_t l = 0; l < p.L; ++l) {
          const int64_t size = p.out_width[l] * p.in_total[l];
          prefetch(Wp[l] + k_next * size, size);
          if (biases[l].has_value())
            prefetch(Bp[l] + k_next * p.out_width[l], p.out_width[l]);
        }
      const T* dirsT = stage_dirs_t<T>(p, dirs, k);
      const int64_t wide = widest_stage(p);
      for_each_chunk(n, chunk_rows, [&](int64_t c0, int64_t m) {
        const int64_t row0 = n0 + c0;
        T* E = p.staged() ? scratch<T>(kPieces, m * pcol.back()) : nullptr;
        for (size_t i = 0; i < p.stages.size(); ++i) {
          const Stage& st = p.stages[i];
          const int64_t at = (p.row0(k) + row0) * st.D;
          stage_forward<T>(st, Xp[i] + at, dirsT + st.dirs_offset, m, E, pcol,
                           scratch<T>(kSin, kBandRows * wide), scratch<T>(kCos, kBandRows * wide),
                           scratch<T>(kPhase, m * wide),
                           st.damped ? Vp[i] + at : nullptr);
        }
        std::vector<int64_t> loff(p.L, 0);
        int64_t ltotal = 0;
        for (int64_t l = 0; l < p.L; ++l)
          if (!full[l]) loff[l] = ltotal, ltotal += m * p.out_width[l];
        T* local = ltotal ? scratch<T>(kLayerOut, ltotal) : nullptr;
        auto out_of = [&](int64_t l) -> T* {
          return full[l] ? Op[l] + (p.row0(k) + row0) * p.out_width[l]
                         : local + loff[l];
        };
        auto operand_of = [&](int64_t s, int64_t& ld) -> const T* {
          if (s >= p.P) return ld = p.out_width[s - p.P], out_of(s - p.P);
          if (p.staged()) return ld = pcol.back(), E + pcol[s];
          return ld = p.in_width[s], Xp[s] + (p.row0(k) + row0) * p.in_width[s];
        };
        for (int64_t l = 0; l < p.L; ++l) {
          const int64_t o = p.out_width[l];
          T* y = out_of(l);
          const T* b = biases[l].has_value() ? Bp[l] + k * o : nullptr;
          int64_t col = 0;
          const auto& ops = operands[l];
          const size_t last = ops.size() - 1;
          for (size_t i = 0; i <= last; ++i) {
            const int64_t d = ops[i].width;
            int64_t ld = 0;
            const T* a = operand_of(ops[i].first, ld);
            if (o <= 4 && acts[l] != kRelu) {  // a head: dot products beat a mostly masked tile
              narrow_product(m, o, d, a, ld, Wp[l] + k * o * p.in_total[l] + col,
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
    const auto Wp = data_of<T>(weights), Xp = data_of<T>(inputs), Op = data_of<T>(outs);
    const auto Bp = data_of<T>(biases), Vp = data_of<T>(variances), GOp = data_of<T>(grad_outs);
    const auto DWp = data_of<T>(dw), DBp = data_of<T>(db), Rp = data_of<T>(result);
    const int64_t chunk_rows = chunk_rows_for(p.in_total, p.out_width, sizeof(T));
    for_each_task(p.K, rows_of, blocks, [&](int64_t k, int64_t block, int64_t n0, int64_t n,
                                            int64_t k_next) {
      if (k_next >= 0 && blocks == 1)  // the next task's weights and gradient rows
        for (int64_t l = 0; l < p.L; ++l) {
          const int64_t size = p.out_width[l] * p.in_total[l];
          if (p.rows(k_next) > 0) prefetch(Wp[l] + k_next * size, size);
          prefetch(DWp[l] + k_next * size, size, /*write=*/true);
        }
      if (n == 0) {  // no rows: this task's share of every gradient is zero
        for (int64_t l = 0; l < p.L; ++l) {
          const int64_t o = p.out_width[l], in = p.in_total[l];
          T* dwl = DWp[l] + (block * p.K + k) * o * in;
          T* dbl = DBp[l] + (block * p.K + k) * o;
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
          return Xp[i] + (p.row0(k) + row0) * p.stages[i].D;
        };
        for (size_t i = 0; i < p.stages.size(); ++i) {
          const Stage& st = p.stages[i];
          stage_forward<T>(st, points(i), dirsT + st.dirs_offset, m, E, pcol,
                           scratch<T>(kSin, kBandRows * wide), scratch<T>(kCos, kBandRows * wide),
                           scratch<T>(kPhase, m * wide),
                           st.damped ? Vp[i] + (p.row0(k) + row0) * st.D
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
          std::memcpy(g + goff[l], GOp[l] + (p.row0(k) + row0) * p.out_width[l],
                      sizeof(T) * m * p.out_width[l]);
          written[l] = 1;
        }
        auto operand_of = [&](int64_t s, int64_t& ld) -> const T* {
          if (s >= p.P)
            return ld = p.out_width[s - p.P],
                   Op[s - p.P] + (p.row0(k) + row0) * p.out_width[s - p.P];
          if (p.staged()) return ld = pcol.back(), E + pcol[s];
          return ld = p.in_width[s], Xp[s] + (p.row0(k) + row0) * p.in_width[s];
        };
        auto grad_of = [&](int64_t s, int64_t& ld) -> T* {  // where a source's gradient goes
          if (s >= p.P) return ld = p.out_width[s - p.P], g + goff[s - p.P];
          if (p.staged()) return ld = pcol.back(), gE ? gE + pcol[s] : nullptr;
          return ld = p.in_width[s],
                 input_grad[s] ? Rp[s] + (p.row0(k) + row0) * p.in_width[s]
                               : nullptr;
        };
        for (int64_t l = p.L - 1; l >= 0; --l) {
          const int64_t o = p.out_width[l], in = p.in_total[l];
          T* gl = g + goff[l];
          if (!written[l]) std::fill(gl, gl + m * o, T(0));  // no gradient reaches this layer
          T* dbl = DBp[l] + (block * p.K + k) * o;
          if (!acc) std::fill(dbl, dbl + o, T(0));
          activation_backward(gl,
                              acts[l] != kIdentity ? Op[l] + (p.row0(k) + row0) * o : nullptr,
                              dbl, m, o, acts[l]);
          T* dwl = DWp[l] + (block * p.K + k) * o * in;
          const T* w = Wp[l] + k * o * in;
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
