"""vMAP's settings, with the paper's and the released configuration's defaults."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class VMapConfig:
    """Every setting of the mapping loop; defaults from the paper / vMAP's released Replica config."""

    mode: Literal["vmap", "imap"] = "vmap"
    """A model per object plus the background ("vmap"), or one model for the whole scene ("imap", the paper's iMAP*)."""
    imap_hidden: int = 256  # hidden width of the single scene model in iMAP mode
    object_hidden: int = 32  # hidden width of every object MLP (paper: 32)
    background_hidden: int = 128  # hidden width of the background MLP (paper: 128)
    num_layers: int = 4  # MLP depth (paper: 4)
    occupancy_scale: float = 10.0  # occupancy = sigmoid(scale · logit) (paper: 10)
    normalisation: Literal["anchored", "grow", "box"] = "anchored"
    """Each field's coordinate frame x_field = (x - centre) / scale: "anchored" - fixed at the object's first box centre with scale object_scale / background_scale metres, so the field never moves in the world (as the released code's fixed obj_scale); "grow" - the box's centre and frame_growth x box_margin x its largest half extent, kept while the box stays inside it (re-fitted, and the field moved, only when the box leaves it); "box" - the current box's centre and box_margin x largest half extent, re-fitted whenever the box grows (earlier versions). docs/results.md has the ablation."""
    background_normalisation: Literal["box", "grow", "anchored"] = "box"
    """The background's (iMAP mode: the scene model's) frame, with the same choices; "box" keeps the scene-level results and held-out views of earlier versions (anchored at 5 m they were worse: scene completion 21.4 against 15.7 cm on default)."""
    object_scale: float = 1.0  # "anchored" frames: object coordinates / this (released obj_scale: 2.0; 1.0 measured better)
    background_scale: float = (
        5.0  # "anchored" frames: background coordinates / this (released bg_scale: 5.0)
    )
    frame_growth: float = 2.5  # "grow" frames: the frame's half size / the box's (room to grow)
    box_margin: float = 1.1  # frames are this much larger than the box's largest half extent
    object_rays: int = 120  # rays per object per step (paper: 120)
    background_rays: int = 1200  # background rays per step (paper: 1200)
    object_stratified: int = 1  # camera→surface samples per object ray (released config: 1)
    background_stratified: int = 5  # camera→surface samples per background ray (released config: 5)
    surface_samples: int = 9  # samples near the surface per ray (released config: 9)
    surface_eps: float = 0.1  # surface samples: std eps/3, clipped to ±eps (metres)
    other_eps: float = 0.05  # how far behind another object's surface its rays are sampled (m)
    bbox_scale: float = 0.2  # 2-D boxes are enlarged by 20% for pixel sampling
    min_box_pixels: int = 10  # objects whose 2-D box is at most this wide are skipped in a frame
    min_depth: float = 0.0  # depth at or below this is invalid
    max_depth: float = 8.0  # the far bound of rays with invalid depth (m)
    association: Literal["gt", "predicted"] = "gt"
    """Use the dataset's ids as they are ("gt"), or associate per-frame ids to map objects ("predicted")."""
    association_threshold: float = 0.5  # fraction of a detection's points inside an object's box
    voxel_size: float = 0.01  # point-cloud downsampling voxel (m)
    min_extent: float = 0.1  # each box extent is at least this (paper: 10 cm)
    box: Literal["obb", "aabb"] = "obb"  # object boxes: oriented (principal axes) or axis-aligned
    background_box: Literal["obb", "aabb"] = "aabb"  # the background's (room's) box
    box_hysteresis: float = 0.1  # keep an OBB's rotation unless a refit is this much smaller
    min_points: int = 4  # valid depth pixels an instance needs to start or grow an object
    object_keyframe_every: int = 25  # frames between an object's keyframes (paper: 25)
    background_keyframe_every: int = 50  # frames between the background's keyframes (paper: 50)
    keyframe_buffer: int = 20  # keyframes kept per object, pruned at random but the latest two
    window: int = 5  # frames sampled per object step: its latest keyframes + the live frame
    iters_per_frame: int = 20  # vectorised training steps per incoming frame
    refine_steps: int = (
        0  # steps over all keyframes after the last frame (0: none; timed in the summary)
    )
    freeze_after: int | None = None  # freeze objects unseen for this many frames (None: never)
    lr: float = 1e-3  # AdamW learning rate (released config: 1e-3)
    weight_decay: float = 0.013  # AdamW weight decay (released config: 0.013)
    colour_weight: float = 5.0  # λ1: weight of the colour loss
    occupancy_weight: float = 10.0  # λ2: weight of the occupancy loss
    mesh_voxel: float = 0.02  # marching-cubes voxel for object meshes (m; background: 2×)
    seed: int = 0  # seeds model initialisation and all sampling

    def __post_init__(self) -> None:
        for name, allowed in (
            ("mode", ("vmap", "imap")),
            ("association", ("gt", "predicted")),
            ("box", ("obb", "aabb")),
            ("background_box", ("obb", "aabb")),
            ("normalisation", ("anchored", "grow", "box")),
            ("background_normalisation", ("anchored", "grow", "box")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("object_rays", "background_rays", "window", "keyframe_buffer", "num_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.keyframe_buffer < 2:
            raise ValueError(f"keyframe_buffer must be >= 2, got {self.keyframe_buffer}")
        for name in ("object_scale", "background_scale", "box_margin"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 (metres), got {getattr(self, name)}")
        if not self.frame_growth >= 1:
            raise ValueError(
                f"frame_growth must be >= 1 (a frame at least as large as the box), "
                f"got {self.frame_growth}"
            )
        if self.refine_steps < 0:
            raise ValueError(f"refine_steps must be >= 0, got {self.refine_steps}")
