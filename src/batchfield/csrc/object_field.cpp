// Fused CPU forward and backward of batchfield's occupancy-colour field, one model per task.
//
// The network is IcosahedralEncoding followed by OccupancyColourMLP (vMAP's object model):
//   P0 = x (f0 D)^T                      [N, nd]      (f0 = pi, D the model's 21 directions)
//   S_l = sin(2^l P0), l = 0 .. F-1      trunk bands l < T, colour bands l >= T
//   E = [x, S_0 .. S_{T-1}]              [N, 3 + nd T], the trunk input (kept feature-major)
//   h_0 = relu(E W_0^T + b_0), h_i = relu(h_{i-1} W_i^T (+ E W_i'^T on skip layers) + b_i)
//   logit = h W_head^T + b_head,  c = relu([h, S_T .. S_{F-1}] W_c^T + b_c),
//   rgb = sigmoid(c W_o^T + b_o).
//
// The batched autograd path evaluates each layer for all K models at once, so every operation
// streams [K, N, width] tensors through memory and runs the per-model products through batched
// GEMM. Here the K models are shared out over the threads instead: each model's whole forward
// (or backward) runs on one thread on its own [N, width] matrices, which stay in that core's
// cache, with no autograd graph and with bias, activation and encoding fused into single passes.
// The higher bands come from the double-angle recursion (sin 2a = 2 sin a cos a,
// cos 2a = (cos a - sin a)(cos a + sin a)), which also gives the backward its cosines.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <atomic>
#include <tuple>
#include <vector>

namespace {

using at::Tensor;

struct Net {
  std::vector<Tensor> w, b;  // trunk layers: [K, H, in], [K, H]
  std::vector<bool> skip;    // does layer i also read the trunk input E?
  Tensor hw, hb;             // occupancy head [K, 1, H], [K, 1]
  Tensor cw, cb;             // colour hidden [K, H, H + C], [K, H]
  Tensor ow, ob;             // colour out [K, 3, H], [K, 3]
};

Net unpack(const std::vector<Tensor>& p, const std::vector<int64_t>& skip_layers) {
  const int64_t nl = (static_cast<int64_t>(p.size()) - 6) / 2;
  TORCH_CHECK(nl >= 1 && static_cast<int64_t>(p.size()) == 2 * nl + 6,
              "object_field: expected 2 * num_layers + 6 parameter tensors, got ", p.size());
  Net net;
  for (int64_t i = 0; i < nl; ++i) {
    net.w.push_back(p[2 * i]);
    net.b.push_back(p[2 * i + 1]);
    net.skip.push_back(false);
  }
  for (auto i : skip_layers) {
    TORCH_CHECK(i >= 1 && i < nl, "object_field: skip layer ", i, " out of range");
    net.skip[i] = true;
  }
  net.hw = p[2 * nl];
  net.hb = p[2 * nl + 1];
  net.cw = p[2 * nl + 2];
  net.cb = p[2 * nl + 3];
  net.ow = p[2 * nl + 4];
  net.ob = p[2 * nl + 5];
  return net;
}

// out= helpers taking the output by value (a row of a stacked result is a temporary view).
void mm_into(Tensor out, const Tensor& a, const Tensor& b) { at::mm_out(out, a, b); }
void addmm_into(Tensor out, const Tensor& bias, const Tensor& a, const Tensor& b) {
  at::addmm_out(out, bias, a, b);
}
void sum_rows_into(Tensor out, const Tensor& g) { at::sum_out(out, g, {0}); }

// z[n, o] = max(z[n, o] + b[o], 0) for a contiguous [N, H] block.
template <typename T>
void bias_relu(T* __restrict z, const T* __restrict b, int64_t N, int64_t H) {
  for (int64_t n = 0; n < N; ++n) {
    T* row = z + n * H;
    for (int64_t o = 0; o < H; ++o) {
      const T v = row[o] + b[o];
      row[o] = v > T(0) ? v : T(0);
    }
  }
}

// g[n, o] = h[n, o] > 0 ? g[n, o] : 0, in place, and gb[o] = sum_n g[n, o].
template <typename T>
void relu_backward(T* __restrict g, const T* __restrict h, T* __restrict gb, int64_t N, int64_t H) {
  for (int64_t o = 0; o < H; ++o) gb[o] = T(0);
  for (int64_t n = 0; n < N; ++n) {
    T* row = g + n * H;
    const T* hr = h + n * H;
    for (int64_t o = 0; o < H; ++o) {
      const T v = hr[o] > T(0) ? row[o] : T(0);
      row[o] = v;
      gb[o] += v;
    }
  }
}

// Band 0 of the encoding for one model, feature-major: P0^T = (f0 D) x^T, [nd, N], with its sine
// and cosine (fresh tensors the recursions below overwrite).
std::tuple<Tensor, Tensor> base_band(const Tensor& xk, const Tensor& dk, double f0) {
  Tensor p0 = at::mm(dk * f0, xk.t());
  return {at::sin(p0), at::cos(p0)};
}

// All bands' sines by the double-angle recursion, feature-major (one row of N values per feature,
// so every loop runs over N contiguous values). Band l < TB goes to row 3 + l*nd + j of trunk,
// band l >= TB to row (l - TB)*nd + j of colour (rows ld apart). s, c ([nd, N]) are consumed.
template <typename T>
void sines_forward(T* s, T* c, int64_t N, int64_t nd, int64_t F, int64_t TB, T* trunk,
                   T* colour, int64_t ld) {
  for (int64_t j = 0; j < nd; ++j) {
    T* __restrict sj = s + j * N;
    T* __restrict cj = c + j * N;
    for (int64_t l = 0; l < F; ++l) {
      T* __restrict dst =
          l < TB ? trunk + (3 + l * nd + j) * ld : colour + ((l - TB) * nd + j) * ld;
      for (int64_t n = 0; n < N; ++n) {
        const T sv = sj[n], cv = cj[n];
        dst[n] = sv;
        sj[n] = T(2) * sv * cv;
        cj[n] = (cv - sv) * (cv + sv);
      }
    }
  }
}

// dL/dP0^T[j, n] = sum_l 2^l dL/dS_l[j, n] cos(2^l P0[j, n]), cosines from the same recursion.
// gtrunk: [nd*TB, N] (trunk sines only), gcolour: [nd*(F-TB), N]; s, c are consumed.
template <typename T>
void sines_backward(T* s, T* c, int64_t N, int64_t nd, int64_t F, int64_t TB, const T* gtrunk,
                    const T* gcolour, T* gp0) {
  for (int64_t j = 0; j < nd; ++j) {
    T* __restrict sj = s + j * N;
    T* __restrict cj = c + j * N;
    T* __restrict acc = gp0 + j * N;
    for (int64_t n = 0; n < N; ++n) acc[n] = T(0);
    T scale = T(1);
    for (int64_t l = 0; l < F; ++l) {
      const T* __restrict g = l < TB ? gtrunk + (l * nd + j) * N : gcolour + ((l - TB) * nd + j) * N;
      for (int64_t n = 0; n < N; ++n) {
        const T sv = sj[n], cv = cj[n];
        acc[n] += scale * g[n] * cv;
        sj[n] = T(2) * sv * cv;
        cj[n] = (cv - sv) * (cv + sv);
      }
      scale *= T(2);
    }
  }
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

struct Dims {
  int64_t K, N, nd, F, TB, H, nl, te, ce;
};

Dims dims(const Tensor& x, const Tensor& dirs, const std::vector<double>& freqs,
          int64_t trunk_bands, const Net& net) {
  Dims d;
  d.K = x.size(0);
  d.N = x.size(1);
  d.nd = dirs.size(1);
  d.F = static_cast<int64_t>(freqs.size());
  d.TB = trunk_bands;
  d.H = net.w[0].size(1);
  d.nl = static_cast<int64_t>(net.w.size());
  d.te = 3 + d.nd * d.TB;
  d.ce = d.nd * (d.F - d.TB);
  return d;
}

}  // namespace

// Returns {logit [K,N,1], rgb [K,N,3], E [K,te,N], Sc [K,ce,N], hidden [nl,K,N,H], c [K,N,H]}:
// the outputs and what the backward reads (the encoded inputs E, Sc feature-major). With
// save = false (inference) the last four are empty and each model's intermediates live only
// while that model is evaluated, so memory grows with the threads, not with K.
std::vector<Tensor> forward(const Tensor& x, const Tensor& dirs, const std::vector<double>& freqs,
                            int64_t trunk_bands, const std::vector<Tensor>& params,
                            const std::vector<int64_t>& skip_layers, bool save) {
  const Net net = unpack(params, skip_layers);
  const Dims d = dims(x, dirs, freqs, trunk_bands, net);
  auto opts = x.options();
  const int64_t S = save ? d.K : 0;
  Tensor E = at::empty({S, d.te, d.N}, opts), Sc = at::empty({S, d.ce, d.N}, opts);
  Tensor hidden = at::empty({d.nl, S, d.N, d.H}, opts), c = at::empty({S, d.N, d.H}, opts);
  Tensor logit = at::empty({d.K, d.N, 1}, opts), rgb = at::empty({d.K, d.N, 3}, opts);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "object_field_forward", [&] {
    for_each_task(d.K, d.N, row_blocks(d.K, d.N), [&](int64_t k, int64_t, int64_t n0, int64_t n) {
      Tensor xk = x[k].narrow(0, n0, n);
      Tensor EkT = save ? E[k].narrow(1, n0, n) : at::empty({d.te, n}, opts);
      Tensor SckT = save ? Sc[k].narrow(1, n0, n) : at::empty({d.ce, n}, opts);
      EkT.narrow(0, 0, 3).copy_(xk.t());
      auto [s0, c0] = base_band(xk, dirs[k], freqs[0]);
      sines_forward<scalar_t>(s0.data_ptr<scalar_t>(), c0.data_ptr<scalar_t>(), n, d.nd, d.F,
                              d.TB, EkT.data_ptr<scalar_t>(),
                              d.ce > 0 ? SckT.data_ptr<scalar_t>() : nullptr, EkT.stride(0));
      Tensor Ek = EkT.t(), Sck = SckT.t();  // [n, te], [n, ce] views for the products
      Tensor h;
      for (int64_t i = 0; i < d.nl; ++i) {
        Tensor out = save ? hidden[i][k].narrow(0, n0, n) : at::empty({n, d.H}, opts);
        Tensor w = net.w[i][k];
        if (i == 0) {
          mm_into(out, Ek, w.t());
        } else if (net.skip[i]) {
          mm_into(out, h, w.narrow(1, 0, d.H).t());
          out.addmm_(Ek, w.narrow(1, d.H, d.te).t());
        } else {
          mm_into(out, h, w.t());
        }
        bias_relu<scalar_t>(out.data_ptr<scalar_t>(), net.b[i][k].data_ptr<scalar_t>(), n, d.H);
        h = out;
      }
      addmm_into(logit[k].narrow(0, n0, n), net.hb[k], h, net.hw[k].t());
      Tensor ck = save ? c[k].narrow(0, n0, n) : at::empty({n, d.H}, opts), cw = net.cw[k];
      mm_into(ck, h, cw.narrow(1, 0, d.H).t());
      if (d.ce > 0) ck.addmm_(Sck, cw.narrow(1, d.H, d.ce).t());
      bias_relu<scalar_t>(ck.data_ptr<scalar_t>(), net.cb[k].data_ptr<scalar_t>(), n, d.H);
      Tensor rk = rgb[k].narrow(0, n0, n);
      addmm_into(rk, net.ob[k], ck, net.ow[k].t());
      rk.sigmoid_();
    });
  });
  return {logit, rgb, E, Sc, hidden, c};
}

// Gradients {d_dirs (undefined unless need_dirs), d_params...} in the order of `params`.
std::vector<Tensor> backward(const Tensor& grad_logit, const Tensor& grad_rgb, const Tensor& x,
                             const Tensor& dirs, const std::vector<double>& freqs,
                             int64_t trunk_bands, const std::vector<Tensor>& params,
                             const std::vector<int64_t>& skip_layers, const Tensor& E,
                             const Tensor& Sc, const Tensor& hidden, const Tensor& c,
                             const Tensor& rgb, bool need_dirs) {
  const Net net = unpack(params, skip_layers);
  const Dims d = dims(x, dirs, freqs, trunk_bands, net);
  // one set of gradients per row block (summed at the end when a model's rows are split)
  const int64_t blocks = row_blocks(d.K, d.N);
  struct Grads {
    std::vector<Tensor> w, b;
    Tensor hw, hb, cw, cb, ow, ob, dirs;
  };
  std::vector<Grads> parts(blocks);
  for (int64_t p = 0; p < blocks; ++p) {
    // every task writes its rows of its block's set; later sets start at zero all the same
    auto like = [&](const Tensor& t) { return p == 0 ? at::empty_like(t) : at::zeros_like(t); };
    Grads& g = parts[p];
    for (int64_t i = 0; i < d.nl; ++i) {
      g.w.push_back(like(net.w[i]));
      g.b.push_back(like(net.b[i]));
    }
    g.hw = like(net.hw), g.hb = like(net.hb), g.cw = like(net.cw), g.cb = like(net.cb);
    g.ow = like(net.ow), g.ob = like(net.ob);
    g.dirs = need_dirs ? like(dirs) : Tensor();
  }
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "object_field_backward", [&] {
    for_each_task(d.K, d.N, blocks, [&](int64_t k, int64_t block, int64_t n0, int64_t n) {
      Grads& g = parts[block];
      auto& gw = g.w;
      auto& gb = g.b;
      Tensor &ghw = g.hw, &ghb = g.hb, &gcw = g.cw, &gcb = g.cb, &gow = g.ow, &gob = g.ob;
      Tensor& gdirs = g.dirs;
      auto rows = [&](const Tensor& t) { return t.narrow(0, n0, n); };
      Tensor h_last = rows(hidden[d.nl - 1][k]), ck = rows(c[k]);
      Tensor Ek = E[k].narrow(1, n0, n).t(), Sck = Sc[k].narrow(1, n0, n).t();
      // colour head
      Tensor go = at::sigmoid_backward(rows(grad_rgb[k]), rows(rgb[k]));  // [n, 3]
      mm_into(gow[k], go.t(), ck);
      sum_rows_into(gob[k], go);
      Tensor gc = at::mm(go, net.ow[k]);  // [N, H]
      relu_backward<scalar_t>(gc.data_ptr<scalar_t>(), ck.data_ptr<scalar_t>(),
                              gcb[k].data_ptr<scalar_t>(), n, d.H);
      Tensor cw = net.cw[k], gcwk = gcw[k];
      mm_into(gcwk.narrow(1, 0, d.H), gc.t(), h_last);
      Tensor gh = at::mm(gc, cw.narrow(1, 0, d.H));  // [N, H]
      Tensor gSc;
      if (d.ce > 0) {
        mm_into(gcwk.narrow(1, d.H, d.ce), gc.t(), Sck);
        if (need_dirs) gSc = at::mm(cw.narrow(1, d.H, d.ce).t(), gc.t());  // [ce, N]
      }
      // occupancy head
      Tensor gl = rows(grad_logit[k]);  // [n, 1]
      mm_into(ghw[k], gl.t(), h_last);
      sum_rows_into(ghb[k], gl);
      gh.addmm_(gl, net.hw[k]);
      // trunk, last layer first; gS ([nd*TB, N]) collects dL/d(trunk sines) from every layer
      // that reads them
      Tensor gS;
      auto add_gS = [&](const Tensor& gz, const Tensor& w_sines) {
        if (gS.defined()) {
          gS.addmm_(w_sines.t(), gz.t());
        } else {
          gS = at::mm(w_sines.t(), gz.t());
        }
      };
      for (int64_t i = d.nl - 1; i >= 0; --i) {
        Tensor gz = gh;  // made the pre-activation gradient in place
        relu_backward<scalar_t>(gz.data_ptr<scalar_t>(), rows(hidden[i][k]).data_ptr<scalar_t>(),
                                gb[i][k].data_ptr<scalar_t>(), n, d.H);
        Tensor w = net.w[i][k], gwk = gw[i][k];
        if (i == 0) {
          mm_into(gwk, gz.t(), Ek);
          if (need_dirs) add_gS(gz, w.narrow(1, 3, d.te - 3));
        } else if (net.skip[i]) {
          mm_into(gwk.narrow(1, 0, d.H), gz.t(), rows(hidden[i - 1][k]));
          mm_into(gwk.narrow(1, d.H, d.te), gz.t(), Ek);
          if (need_dirs) add_gS(gz, w.narrow(1, d.H + 3, d.te - 3));
          gh = at::mm(gz, w.narrow(1, 0, d.H));
        } else {
          mm_into(gwk, gz.t(), rows(hidden[i - 1][k]));
          gh = at::mm(gz, w);
        }
      }
      if (!need_dirs) return;
      // encoding: dD = f0 (dL/dP0)^T x
      Tensor xk = rows(x[k]);
      auto [s0, c0] = base_band(xk, dirs[k], freqs[0]);
      Tensor gp0 = at::empty_like(s0);  // [nd, n]
      sines_backward<scalar_t>(s0.data_ptr<scalar_t>(), c0.data_ptr<scalar_t>(), n, d.nd, d.F,
                               d.TB, gS.data_ptr<scalar_t>(),
                               d.ce > 0 ? gSc.data_ptr<scalar_t>() : nullptr,
                               gp0.data_ptr<scalar_t>());
      Tensor gd = gdirs[k];
      mm_into(gd, gp0, xk);
      gd.mul_(freqs[0]);
    });
  });
  Grads& g = parts[0];
  for (int64_t p = 1; p < blocks; ++p) {
    for (int64_t i = 0; i < d.nl; ++i) {
      g.w[i].add_(parts[p].w[i]);
      g.b[i].add_(parts[p].b[i]);
    }
    g.hw.add_(parts[p].hw), g.hb.add_(parts[p].hb), g.cw.add_(parts[p].cw);
    g.cb.add_(parts[p].cb), g.ow.add_(parts[p].ow), g.ob.add_(parts[p].ob);
    if (need_dirs) g.dirs.add_(parts[p].dirs);
  }
  std::vector<Tensor> grads{g.dirs};
  for (int64_t i = 0; i < d.nl; ++i) {
    grads.push_back(g.w[i]);
    grads.push_back(g.b[i]);
  }
  for (const Tensor& t : {g.hw, g.hb, g.cw, g.cb, g.ow, g.ob}) grads.push_back(t);
  return grads;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "fused occupancy-colour field: forward for K stacked models");
  m.def("backward", &backward, "fused occupancy-colour field: backward for K stacked models");
}
