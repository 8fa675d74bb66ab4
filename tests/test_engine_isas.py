"""Every micro-kernel this CPU can execute is built and tested, not only the best one.

On an AVX-512 machine the AVX2 kernel (and the portable build, whose float32 products run through
``at::mm``) would otherwise never run. Each build is selected with ``BATCHFIELD_ENGINE_ISA``, built
in a subprocess (into the shared extension cache, keyed by its flags) and checked against torch:
a program with a Fourier stage, dense and packed, forward and backward.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from batchfield import _backend

ORDER = ["portable", "avx2", "avx512"]
RUNNABLE = ORDER[: ORDER.index(_backend._build_variant()[0]) + 1]

CHECK = r"""
import sys, torch
from batchfield import _backend
from batchfield.engine import FourierStage, Layer, run_program
isa = sys.argv[1]
kernel = _backend.fused_kernel()
assert kernel is not None, _backend.fused_kernel_error()
assert kernel.own_gemm_isa() == ("" if isa == "portable" else isa), kernel.own_gemm_isa()
g = torch.Generator().manual_seed(0)
K, N = 3, 257
x = torch.rand(K, N, 3, generator=g)
dirs = torch.randn(K, 5, 3, generator=g).requires_grad_()
stage = FourierStage(dirs, 1.0, (0, 4), True)
w0 = (torch.randn(K, 37, 43, generator=g) * 0.2).requires_grad_()
b0 = torch.randn(K, 37, generator=g).requires_grad_()
w1 = (torch.randn(K, 2, 37, generator=g) * 0.2).requires_grad_()
layers = [Layer(w0, b0, (0, 1), 1), Layer(w1, None, (2,), 0)]

def reference(xk, k):
    phase = xk @ dirs[k].T
    bands = [f(phase * 2.0**b) for b in range(4) for f in (torch.sin, torch.cos)]
    e = torch.cat([xk] + bands, -1)
    return torch.relu(e @ w0[k].T + b0[k]) @ w1[k].T

(y,) = run_program([x], layers, [1], stage)
gy = torch.randn(y.shape, generator=g)
got = torch.autograd.grad((y * gy).sum(), [w0, b0, w1, dirs])
ref = torch.stack([reference(x[k], k) for k in range(K)])
want = torch.autograd.grad((ref * gy).sum(), [w0, b0, w1, dirs])
torch.testing.assert_close(y, ref, atol=1e-4, rtol=1e-4)
for a, b in zip(got, want):
    torch.testing.assert_close(a, b, atol=2e-3, rtol=1e-3)
counts = torch.tensor([100, 0, 57])
rows = x.reshape(-1, 3)[:157]
(yp,) = run_program([rows], layers, [1], stage, counts)
torch.testing.assert_close(yp[:100], reference(rows[:100], 0), atol=1e-4, rtol=1e-4)
torch.testing.assert_close(yp[100:], reference(rows[100:], 2), atol=1e-4, rtol=1e-4)
print("ok", isa)
"""


@pytest.mark.slow
@pytest.mark.parametrize("isa", RUNNABLE)
def test_every_kernel_this_cpu_runs_is_built_and_correct(isa):
    env = {**os.environ, "BATCHFIELD_ENGINE_ISA": isa}
    env.pop("BATCHFIELD_FUSED", None)
    done = subprocess.run(
        [sys.executable, "-c", CHECK, isa], env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith(f"ok {isa}")
