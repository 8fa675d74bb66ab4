"""The two field recipes of ``shape-fields fit`` and what a reader needs to decode a stored row.

``batchfield`` (the default)
    The field sees its shape in the shape's own box ``[-1, 1]³`` through a frequency encoding with
    frequencies ``π·2^l``; AdamW; a batch is drawn from a pool of ``points`` points (half uniform
    in the box, half within 5 cm of the surface) plus a fraction of fresh uniform points with
    exact labels; a shape is finished after ``max_steps`` steps or when its loss EMA stops
    improving.

``hyperdiffusion``
    HyperDiffusion's MLP3D and its overfitting loop as released (Erkoç et al., ICCV 2023):

    - the shape is centred on the mean of its surface's vertices and scaled so that its largest
      coordinate is 0.475 (``0.5 × 0.95``); the field's box is ``[-0.5, 0.5]³``;
    - encoding ``[x, sin(2^l x), cos(2^l x)]`` for ``l < bands`` — frequencies ``2^l``, no π;
    - ``layers`` hidden ReLU layers of ``hidden`` units and one output, ``nn.Linear``'s
      initialisation; the output is an occupancy logit;
    - the pool: ``points`` points on the surface, each moved by ``N(0, 0.01²)`` per axis, and
      ``points`` uniform points in the box (HyperDiffusion's ``n_points: 100000`` makes 200 000);
      labels by the exact occupancy (procedural shapes) or the winding number (meshes);
    - a batch is ``batch`` indices drawn with replacement from the pool; the loss is the *sum*
      over the batch of the binary cross-entropy with logits; an epoch is ``len(pool) // batch``
      batches;
    - Adam (``lr`` 1e-2, no weight decay) with ``ReduceLROnPlateau`` on the epoch's mean loss
      (patience 10, factor 0.8, threshold 0, learning rate at least 1e-5), and the shape is
      finished after 50 epochs without a new best loss, or after ``max_epochs``.

    Its rows decode with HyperDiffusion's own ``MLP3D(out_size=1, hidden_neurons=[hidden] *
    layers, multires=bands, output_type="occ")``: the manifest's ``decoder.mlp3d`` gives the
    ``state_dict`` key of every piece of a row.

For procedural shapes (no mesh), the "surface" is marching cubes of the exact occupancy at
:data:`SURFACE_RESOLUTION` points per axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

import batchfield as bf

from .meshes import surface_samples

__all__ = [
    "HYPERDIFFUSION",
    "RECIPES",
    "FieldView",
    "Plateau",
    "decoder_spec",
    "field_view",
    "hyperdiffusion_pool",
]

RECIPES = ("batchfield", "hyperdiffusion")

#: HyperDiffusion's released overfitting settings that the ``hyperdiffusion`` recipe fixes
HYPERDIFFUSION = {
    "lr": 1e-2,  # Adam
    "extent": 0.475,  # 0.5 * 0.95: the largest coordinate of a normalised shape
    "box": 0.5,  # uniform points in [-0.5, 0.5]^3
    "surface_noise": 0.01,  # std of the jitter of surface points
    "lr_patience": 10,  # ReduceLROnPlateau(patience=10, factor=0.8, threshold=0, min_lr=1e-5)
    "lr_factor": 0.8,
    "min_lr": 1e-5,
    "stop_patience": 50,  # epochs without a new best loss
}

SURFACE_RESOLUTION = 96


@dataclass
class FieldView:
    """A shape as its field sees it: ``x_field = (x_shape - centre) · factor``.

    It has the shape's attributes (``index``, ``name``, ``source``, ``digest``,
    ``cheap_occupancy``), ``occupancy`` of points in field coordinates, ``normalisation`` that maps
    field coordinates back to the source file's (``x_source = x_field · scale + centre``), and —
    for the ``hyperdiffusion`` recipe — the surface mesh in field coordinates.
    """

    shape: Any
    centre: Tensor  #: [3] float64, in the shape's box
    factor: float
    half: float  #: the field's box is [-half, half]^3
    vertices: np.ndarray | None = None  #: the surface in field coordinates
    faces: np.ndarray | None = None

    @property
    def index(self) -> int:
        return self.shape.index

    @property
    def name(self) -> str:
        return self.shape.name

    @property
    def source(self) -> str:
        return self.shape.source

    @property
    def digest(self) -> str:
        return self.shape.digest

    @property
    def cheap_occupancy(self) -> bool:
        return getattr(self.shape, "cheap_occupancy", False)

    @property
    def normalisation(self) -> dict:
        base = self.shape.normalisation  # x_source = x_shape * s + c
        s, c = float(base["scale"]), np.asarray(base["centre"], dtype=np.float64)
        centre = self.centre.numpy() * s + c
        return {"centre": centre.tolist(), "scale": s / self.factor}

    def occupancy(self, points: Tensor) -> Tensor:
        """``points [N, 3]`` in field coordinates → ``[N]`` bool."""
        p = points.to(torch.float64) / self.factor + self.centre
        return self.shape.occupancy(p)


def _surface_of(shape) -> tuple[np.ndarray, np.ndarray]:
    """The shape's surface in its own box: its mesh, or marching cubes of its exact occupancy."""
    vertices = getattr(shape, "vertices", None)
    if vertices is not None:
        return np.asarray(vertices, dtype=np.float64), np.asarray(shape.faces)
    (mesh,) = bf.mesh.mesh_fields(
        lambda p: shape.occupancy(p[0]).float()[None],
        torch.eye(4)[None],
        torch.ones(1, 3),
        resolution=SURFACE_RESOLUTION,
        colour=False,
    )
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)


def field_view(shape, recipe: str) -> FieldView:
    """The shape as the fields of ``recipe`` see it (see the module docstring)."""
    if recipe == "batchfield":
        return FieldView(shape, torch.zeros(3, dtype=torch.float64), 1.0, 1.0)
    if recipe != "hyperdiffusion":
        raise ValueError(f"unknown field recipe {recipe!r}; choose one of {RECIPES}")
    v, f = _surface_of(shape)
    if len(f) == 0:
        raise ValueError(f"shape {shape.name}: no surface to normalise it by")
    mean = v.mean(axis=0)
    extent = float(np.abs(v - mean).max())
    if not extent > 0:
        raise ValueError(f"shape {shape.name}: its surface has no extent")
    factor = HYPERDIFFUSION["extent"] / extent
    return FieldView(
        shape,
        torch.from_numpy(mean),
        factor,
        HYPERDIFFUSION["box"],
        vertices=(v - mean) * factor,
        faces=f,
    )


def hyperdiffusion_pool(
    view: FieldView, count: int, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """HyperDiffusion's training pool: ``count`` jittered surface points, then ``count`` uniform
    points in the box. Returns ``(points [2·count, 3] float32, labels [2·count] float32)``."""
    assert view.vertices is not None and view.faces is not None
    surface = surface_samples(view.vertices, view.faces, count, generator)
    surface = surface + HYPERDIFFUSION["surface_noise"] * torch.randn(
        count, 3, generator=generator, dtype=torch.float64
    )
    half = HYPERDIFFUSION["box"]
    uniform = (torch.rand(count, 3, generator=generator, dtype=torch.float64) * 2 - 1) * half
    points = torch.cat([surface, uniform])
    return points.float(), view.occupancy(points).float()


@dataclass
class Plateau:
    """One shape's learning-rate schedule and early stop, as HyperDiffusion's loop runs them after
    every epoch: ``torch.optim.lr_scheduler.ReduceLROnPlateau(mode="min", patience, factor,
    threshold=0, min_lr)`` on the epoch's mean loss, the rate kept at least ``min_lr``, and a stop
    after ``stop_patience`` epochs in a row without a new best loss."""

    lr: float
    best: float = math.inf  #: the scheduler's best
    bad: int = 0  #: the scheduler's bad epochs
    best_loss: float = math.inf  #: the early stop's best
    stale: int = 0  #: the early stop's bad epochs
    epochs: int = 0

    def epoch_end(self, loss: float) -> bool:
        """Account one finished epoch of mean loss ``loss``; ``True`` when the shape is done."""
        hd = HYPERDIFFUSION
        self.epochs += 1
        if loss < self.best:  # threshold 0, mode "min"
            self.best, self.bad = loss, 0
        else:
            self.bad += 1
        if self.bad > hd["lr_patience"]:
            new = max(self.lr * hd["lr_factor"], hd["min_lr"])
            if self.lr - new > 1e-8:  # ReduceLROnPlateau's eps
                self.lr = new
            self.bad = 0
        self.lr = max(self.lr, hd["min_lr"])
        if self.best_loss > loss:
            self.best_loss, self.stale = loss, 0
        else:
            self.stale += 1
        return self.stale == hd["stop_patience"]


def _mlp3d_key(name: str, layers: int) -> str:
    """``1.layers.2.weight`` → ``layers.2.weight``; ``1.head.bias`` → ``layers.<layers>.bias``."""
    parts = name.split(".")
    if parts[1] == "head":
        return f"layers.{layers}.{parts[2]}"
    return ".".join(parts[1:])


def decoder_spec(cfg, architecture: list) -> dict:
    """Everything needed to decode a row of the dataset without this project (the manifest's
    ``decoder`` entry)."""
    half = 1.0 if cfg.field == "batchfield" else HYPERDIFFUSION["box"]
    base = math.pi if cfg.field == "batchfield" else 1.0
    widths = [3 * (2 * cfg.bands + 1)] + [cfg.hidden] * cfg.layers + [1]
    spec: dict[str, Any] = {
        "input": (
            "a point x [3] in the field's box, x = (x_source - centre) / scale with the "
            "shape's 'normalisation' entry"
        ),
        "box": [-half, half],
        "encoding": {
            "kind": "frequency",
            "include_input": True,
            "bands": cfg.bands,
            "base": base,
            "frequencies": [base * 2.0**band for band in range(cfg.bands)],
            "layout": "[x, sin(f_0 x), cos(f_0 x), sin(f_1 x), cos(f_1 x), ...], each a 3-vector",
            "out_features": widths[0],
        },
        "layers": [[widths[i], widths[i + 1]] for i in range(len(widths) - 1)],
        "activation": "relu after every layer but the last",
        "row": (
            "the 'architecture' pieces in order, each flattened row-major: "
            "weights [out, in] as nn.Linear.weight, then biases [out]"
        ),
        "output": (
            "one occupancy logit y: sigmoid(y) is the probability that x is inside; "
            "inside where y > 0"
        ),
    }
    if cfg.field == "hyperdiffusion":
        spec["mlp3d"] = {
            "out_size": 1,
            "hidden_neurons": [cfg.hidden] * cfg.layers,
            "multires": cfg.bands,
            "output_type": "occ",
            "state_dict_keys": [_mlp3d_key(name, cfg.layers) for name, _ in architecture],
        }
    return spec
