// Adam(W) of BatchedAdamW in one pass per slot, and the per-slot finite check of the gradients.
// Part of batchfield's fused CPU engine: included, in order, by engine.cpp (one translation unit).
#pragma once

#include "tasks.h"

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
// ...] each, contiguous): one read-only pass, a bool per slot. The work is cut parameter by
// parameter into runs of the selected slots in the order given (about kRun elements each), so
// each thread streams through contiguous memory (slot by slot across all parameters, the reads
// jumped between a dozen short rows and ran at a third of the speed).
std::vector<bool> finite_slots(const std::vector<Tensor>& grads, const std::vector<int64_t>& slots) {
  const int64_t ns = static_cast<int64_t>(slots.size());
  for (const Tensor& g : grads) {
    TORCH_CHECK(g.is_cpu() && g.is_contiguous() && g.dim() >= 1,
                "finite_slots: gradients must be contiguous CPU tensors [capacity, ...]");
    for (int64_t s : slots)
      TORCH_CHECK(s >= 0 && s < g.size(0), "finite_slots: slot ", s, " out of range");
  }
  std::vector<char> bad(ns * static_cast<int64_t>(grads.size()), 0);  // [tensor, slot]
  constexpr int64_t kRun = 16384;
  struct Run {
    int64_t j, q0, q1;  // tensor, the slots' positions [q0, q1)
  };
  std::vector<Run> runs;
  for (size_t j = 0; j < grads.size(); ++j) {
    const int64_t row = grads[j].size(0) ? grads[j].numel() / grads[j].size(0) : 0;
    const int64_t per_run = std::max<int64_t>(1, kRun / std::max<int64_t>(1, row));
    for (int64_t q = 0; q < ns; q += per_run)
      runs.push_back({static_cast<int64_t>(j), q, std::min(ns, q + per_run)});
  }
  AT_DISPATCH_FLOATING_TYPES(grads.empty() ? at::kFloat : grads[0].scalar_type(), "finite_slots", [&] {
    using T = scalar_t;
    for (const Tensor& g : grads)
      TORCH_CHECK(g.scalar_type() == grads[0].scalar_type(), "finite_slots: dtypes differ");
    at::parallel_for(0, static_cast<int64_t>(runs.size()), 1, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const Run& run = runs[r];
        const Tensor& g = grads[run.j];
        const int64_t row = g.numel() / g.size(0);
        const T* x = g.data_ptr<T>();
        for (int64_t q = run.q0; q < run.q1; ++q)
          bad[run.j * ns + q] = !all_finite(x + slots[q] * row, row);
      }
    });
  });
  std::vector<bool> ok(ns, true);
  for (size_t j = 0; j < grads.size(); ++j)
    for (int64_t q = 0; q < ns; ++q)
      if (bad[j * ns + q]) ok[q] = false;
  return ok;
}
