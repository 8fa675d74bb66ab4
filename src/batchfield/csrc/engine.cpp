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
//
// The source is split by job, each part a header that this file includes in order:
//   common.h     includes, instruction-set switches, per-thread scratch
//   kernels.h    the micro-kernel, the products, transposes, sin / cos
//   tasks.h      chunks of rows, threads, denormals, rows grouped by key
//   stage.h      the Fourier stage
//   program.h    a program's layers and their checks
//   pool.h       reused output buffers
//   chain.h      the forward and the backward
//   optimiser.h  Adam(W) and the finite check
//   engine.cpp   the Python bindings (by keyword: the names are the contract)

#include "chain.h"
#include "optimiser.h"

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
  m.def("group_rows", &group_rows,
        "rows grouped by an integer key in [0, n_keys), stably: (order, inverse)",
        py::arg("keys"), py::arg("n_keys"));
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
