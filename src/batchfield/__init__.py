"""batchfield: vectorised neural-field primitives for PyTorch — many small fields trained at once.

The core objects:

* :class:`ModelBank` — many same-architecture models in stacked slots, added/removed/frozen on the
  fly, each with its own AdamW state and hyper-parameters;
* :mod:`batchfield.nn` — stacked layers (:class:`~batchfield.nn.StackedLinear`,
  :class:`~batchfield.nn.StackedMLP`, :class:`~batchfield.nn.OccupancyColourMLP`) and
  :class:`~batchfield.nn.Chain` and :class:`~batchfield.nn.Parallel` (several inputs, each with
  its own encoding) to compose them;
* :mod:`batchfield.engine` — the fused CPU engine that runs any stacked MLP program (forward and
  backward) for many models at once;
* :mod:`batchfield.fused` — :class:`~batchfield.fused.OccupancyColourField`, vMAP's object model
  (encoding + decoder) as one module whose stacked CPU forward and backward run in a fused C++
  kernel;
* :mod:`batchfield.packed` — packed evaluation, ``bank(x, model_ids=ids)``: points routed to
  models by id, any number per model, no padding;
* :mod:`batchfield.optim` — :class:`~batchfield.optim.BatchedAdamW` / ``BatchedAdam``;
* :mod:`batchfield.encoding` — frequency, integrated and icosahedral encodings with per-model
  normalisation;
* :mod:`batchfield.rays` — pinhole rays, frame transforms, batched ray–AABB / ray–OBB tests;
* :mod:`batchfield.sampling` — stratified, surface and depth-guided samplers;
* :mod:`batchfield.render` — occupancy rendering (termination weights, depth, colour, variance);
* :mod:`batchfield.losses` — vMAP's per-model objective;
* :mod:`batchfield.mesh` — batched grid queries in oriented boxes, marching cubes, PLY
  (needs the ``mesh`` extra: scikit-image);
* :mod:`batchfield.io` — atomic, tensors-only checkpoints.
"""

from . import (
    encoding,
    engine,
    fused,
    io,
    losses,
    mesh,
    nn,
    optim,
    packed,
    rays,
    render,
    sampling,
    slots,
)
from .bank import ModelBank
from .fused import OccupancyColourField
from .io import load_bank, load_state, save_bank, save_state
from .nn import Chain, OccupancyColourMLP, Parallel, StackedLinear, StackedMLP, StackedModule
from .optim import BatchedAdam, BatchedAdamW
from .slots import SlotTable

__version__ = "0.1.0.dev0"

__all__ = [
    "BatchedAdam",
    "BatchedAdamW",
    "Chain",
    "ModelBank",
    "OccupancyColourField",
    "OccupancyColourMLP",
    "Parallel",
    "SlotTable",
    "StackedLinear",
    "StackedMLP",
    "StackedModule",
    "__version__",
    "encoding",
    "engine",
    "fused",
    "io",
    "load_bank",
    "load_state",
    "losses",
    "mesh",
    "nn",
    "optim",
    "packed",
    "rays",
    "render",
    "sampling",
    "save_bank",
    "save_state",
    "slots",
]
