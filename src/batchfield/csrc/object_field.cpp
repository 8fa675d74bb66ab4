// Fused CPU forward and backward of batchfield's occupancy-colour field, one model per task.
//
// The network is IcosahedralEncoding followed by OccupancyColourMLP (vMAP's object model):
//   P0 = x (f0 D)^T                      [N, nd]      (f0 = pi, D the model's 21 directions)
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
// cache, with no autograd graph and with bias, activation and encoding fused into single passes.
// The higher bands come from the double-angle recursion (sin 2a = 2 sin a cos a,
// cos 2a = (cos a - sin a)(cos a + sin a)), which also gives the backward its cosines.
#include <torch/extension.h>

#include <ATen/Parallel.h>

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

// Band 0 of the encoding for one model: P0 = x (f0 D)^T, [N, nd], with its sine and cosine.
std::tuple<Tensor, Tensor> base_band(const Tensor& xk, const Tensor& dk, double f0) {
  Tensor p0 = at::mm(xk, (dk * f0).t());
  return {at::sin(p0), at::cos(p0)};
}

// All bands' sines by the double-angle recursion. Band l < TB goes to trunk[n, 3 + l*nd + j]
// (row stride ts), band l >= TB to colour[n, (l - TB)*nd + j] (row stride cs).
template <typename T>
void sines_forward(const T* __restrict s0, const T* __restrict c0, int64_t N, int64_t nd,
                   int64_t F, int64_t TB, T* trunk, int64_t ts, T* colour, int64_t cs,
                   T* __restrict s, T* __restrict c) {
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t j = 0; j < nd; ++j) {
      s[j] = s0[n * nd + j];
      c[j] = c0[n * nd + j];
    }
    for (int64_t l = 0; l < F; ++l) {
      T* __restrict dst = l < TB ? trunk + n * ts + 3 + l * nd : colour + n * cs + (l - TB) * nd;
      for (int64_t j = 0; j < nd; ++j) {
        const T sj = s[j], cj = c[j];
        dst[j] = sj;
        s[j] = T(2) * sj * cj;
        c[j] = (cj - sj) * (cj + sj);
      }
    }
  }
}

// dL/dP0[n, j] = sum_l 2^l dL/dS_l[n, j] cos(2^l P0[n, j]), cosines from the same recursion.
template <typename T>
void sines_backward(const T* __restrict s0, const T* __restrict c0, int64_t N, int64_t nd,
                    int64_t F, int64_t TB, const T* gtrunk, int64_t gts, const T* gcolour,
                    int64_t gcs, T* gp0, T* __restrict s, T* __restrict c) {
  for (int64_t n = 0; n < N; ++n) {
    T* __restrict acc = gp0 + n * nd;
    for (int64_t j = 0; j < nd; ++j) {
      s[j] = s0[n * nd + j];
      c[j] = c0[n * nd + j];
      acc[j] = T(0);
    }
    T scale = T(1);
    for (int64_t l = 0; l < F; ++l) {
      const T* __restrict g =
          l < TB ? gtrunk + n * gts + l * nd : gcolour + n * gcs + (l - TB) * nd;
      for (int64_t j = 0; j < nd; ++j) {
        const T sj = s[j], cj = c[j];
        acc[j] += scale * g[j] * cj;
        s[j] = T(2) * sj * cj;
        c[j] = (cj - sj) * (cj + sj);
      }
      scale *= T(2);
    }
  }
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

// Returns {logit [K,N,1], rgb [K,N,3], E [K,N,te], Sc [K,N,ce], hidden [nl,K,N,H], c [K,N,H]}:
// the outputs and what the backward reads.
std::vector<Tensor> forward(const Tensor& x, const Tensor& dirs, const std::vector<double>& freqs,
                            int64_t trunk_bands, const std::vector<Tensor>& params,
                            const std::vector<int64_t>& skip_layers) {
  const Net net = unpack(params, skip_layers);
  const Dims d = dims(x, dirs, freqs, trunk_bands, net);
  auto opts = x.options();
  Tensor E = at::empty({d.K, d.N, d.te}, opts), Sc = at::empty({d.K, d.N, d.ce}, opts);
  Tensor hidden = at::empty({d.nl, d.K, d.N, d.H}, opts), c = at::empty({d.K, d.N, d.H}, opts);
  Tensor logit = at::empty({d.K, d.N, 1}, opts), rgb = at::empty({d.K, d.N, 3}, opts);
  at::parallel_for(0, d.K, 1, [&](int64_t begin, int64_t end) {
    // worker threads do not inherit the caller's autograd state: skip autograd dispatch here
    at::AutoDispatchBelowADInplaceOrView guard;
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "object_field_forward", [&] {
      std::vector<scalar_t> s(d.nd), cc(d.nd);
      for (int64_t k = begin; k < end; ++k) {
        Tensor xk = x[k], Ek = E[k], Sck = Sc[k];
        Ek.narrow(1, 0, 3).copy_(xk);
        auto [s0, c0] = base_band(xk, dirs[k], freqs[0]);
        sines_forward<scalar_t>(s0.data_ptr<scalar_t>(), c0.data_ptr<scalar_t>(), d.N, d.nd, d.F,
                                d.TB, Ek.data_ptr<scalar_t>(), d.te,
                                d.ce > 0 ? Sck.data_ptr<scalar_t>() : nullptr, d.ce, s.data(),
                                cc.data());
        Tensor h;
        for (int64_t i = 0; i < d.nl; ++i) {
          Tensor out = hidden[i][k], w = net.w[i][k];
          if (i == 0) {
            mm_into(out, Ek, w.t());
          } else if (net.skip[i]) {
            mm_into(out, h, w.narrow(1, 0, d.H).t());
            out.addmm_(Ek, w.narrow(1, d.H, d.te).t());
          } else {
            mm_into(out, h, w.t());
          }
          bias_relu<scalar_t>(out.data_ptr<scalar_t>(), net.b[i][k].data_ptr<scalar_t>(), d.N,
                              d.H);
          h = out;
        }
        addmm_into(logit[k], net.hb[k], h, net.hw[k].t());
        Tensor ck = c[k], cw = net.cw[k];
        mm_into(ck, h, cw.narrow(1, 0, d.H).t());
        if (d.ce > 0) ck.addmm_(Sck, cw.narrow(1, d.H, d.ce).t());
        bias_relu<scalar_t>(ck.data_ptr<scalar_t>(), net.cb[k].data_ptr<scalar_t>(), d.N, d.H);
        Tensor rk = rgb[k];
        addmm_into(rk, net.ob[k], ck, net.ow[k].t());
        rk.sigmoid_();
      }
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
  std::vector<Tensor> gw, gb;
  for (int64_t i = 0; i < d.nl; ++i) {
    gw.push_back(at::empty_like(net.w[i]));
    gb.push_back(at::empty_like(net.b[i]));
  }
  Tensor ghw = at::empty_like(net.hw), ghb = at::empty_like(net.hb);
  Tensor gcw = at::empty_like(net.cw), gcb = at::empty_like(net.cb);
  Tensor gow = at::empty_like(net.ow), gob = at::empty_like(net.ob);
  Tensor gdirs = need_dirs ? at::empty_like(dirs) : Tensor();
  at::parallel_for(0, d.K, 1, [&](int64_t begin, int64_t end) {
    at::AutoDispatchBelowADInplaceOrView guard;
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "object_field_backward", [&] {
      std::vector<scalar_t> s(d.nd), cc(d.nd);
      for (int64_t k = begin; k < end; ++k) {
        Tensor h_last = hidden[d.nl - 1][k], ck = c[k], Ek = E[k];
        // colour head
        Tensor go = at::sigmoid_backward(grad_rgb[k], rgb[k]);  // [N, 3]
        mm_into(gow[k], go.t(), ck);
        sum_rows_into(gob[k], go);
        Tensor gc = at::mm(go, net.ow[k]);  // [N, H]
        relu_backward<scalar_t>(gc.data_ptr<scalar_t>(), ck.data_ptr<scalar_t>(),
                                gcb[k].data_ptr<scalar_t>(), d.N, d.H);
        Tensor cw = net.cw[k], gcwk = gcw[k];
        mm_into(gcwk.narrow(1, 0, d.H), gc.t(), h_last);
        Tensor gh = at::mm(gc, cw.narrow(1, 0, d.H));  // [N, H]
        Tensor gSc;
        if (d.ce > 0) {
          mm_into(gcwk.narrow(1, d.H, d.ce), gc.t(), Sc[k]);
          if (need_dirs) gSc = at::mm(gc, cw.narrow(1, d.H, d.ce));
        }
        // occupancy head
        Tensor gl = grad_logit[k];  // [N, 1]
        mm_into(ghw[k], gl.t(), h_last);
        sum_rows_into(ghb[k], gl);
        gh.addmm_(gl, net.hw[k]);
        // trunk, last layer first; gS collects dL/d(trunk sines) from every layer reading them
        Tensor gS;
        auto add_gS = [&](const Tensor& gz, const Tensor& w_sines) {
          if (gS.defined()) {
            gS.addmm_(gz, w_sines);
          } else {
            gS = at::mm(gz, w_sines);
          }
        };
        for (int64_t i = d.nl - 1; i >= 0; --i) {
          Tensor gz = gh;  // made the pre-activation gradient in place
          relu_backward<scalar_t>(gz.data_ptr<scalar_t>(), hidden[i][k].data_ptr<scalar_t>(),
                                  gb[i][k].data_ptr<scalar_t>(), d.N, d.H);
          Tensor w = net.w[i][k], gwk = gw[i][k];
          if (i == 0) {
            mm_into(gwk, gz.t(), Ek);
            if (need_dirs) add_gS(gz, w.narrow(1, 3, d.te - 3));
          } else if (net.skip[i]) {
            mm_into(gwk.narrow(1, 0, d.H), gz.t(), hidden[i - 1][k]);
            mm_into(gwk.narrow(1, d.H, d.te), gz.t(), Ek);
            if (need_dirs) add_gS(gz, w.narrow(1, d.H + 3, d.te - 3));
            gh = at::mm(gz, w.narrow(1, 0, d.H));
          } else {
            mm_into(gwk, gz.t(), hidden[i - 1][k]);
            gh = at::mm(gz, w);
          }
        }
        if (!need_dirs) continue;
        // encoding: dD = f0 (dL/dP0)^T x
        Tensor xk = x[k];
        auto [s0, c0] = base_band(xk, dirs[k], freqs[0]);
        Tensor gp0 = at::empty_like(s0);
        sines_backward<scalar_t>(s0.data_ptr<scalar_t>(), c0.data_ptr<scalar_t>(), d.N, d.nd, d.F,
                                 d.TB, gS.data_ptr<scalar_t>(), d.te - 3,
                                 d.ce > 0 ? gSc.data_ptr<scalar_t>() : nullptr, d.ce,
                                 gp0.data_ptr<scalar_t>(), s.data(), cc.data());
        Tensor gd = gdirs[k];
        mm_into(gd, gp0.t(), xk);
        gd.mul_(freqs[0]);
      }
    });
  });
  std::vector<Tensor> grads{gdirs};
  for (int64_t i = 0; i < d.nl; ++i) {
    grads.push_back(gw[i]);
    grads.push_back(gb[i]);
  }
  for (const Tensor& t : {ghw, ghb, gcw, gcb, gow, gob}) grads.push_back(t);
  return grads;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "fused occupancy-colour field: forward for K stacked models");
  m.def("backward", &backward, "fused occupancy-colour field: backward for K stacked models");
}
