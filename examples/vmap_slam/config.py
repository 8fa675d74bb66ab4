"""vMAP's settings, with the paper's and the released configuration's defaults."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class VMapConfig:
    """Every setting of the mapping loop; defaults from the paper / vMAP's released Replica config."""

    # models
    mode: str = (
        "vmap"  #: "vmap": one model per object + background; "imap": the whole scene as one model
    )
    imap_hidden: int = (
        256  #: hidden width of the single scene model in iMAP mode (the paper's iMAP*)
    )
    object_hidden: int = 32  #: hidden width of every object MLP (paper: 32)
    background_hidden: int = 128  #: hidden width of the background MLP (paper: 128)
    num_layers: int = 4  #: MLP depth (paper: 4)
    occupancy_scale: float = 10.0  #: o = sigmoid(10 · logit)
    # normalisation: coordinates are divided by the box half-size × this margin
    box_margin: float = 1.1
    # sampling
    object_rays: int = 120  #: rays per object per step (paper: 120)
    background_rays: int = 1200  #: background rays per step (paper: 1200)
    object_stratified: int = 1  #: camera→surface samples per object ray (released config: 1)
    background_stratified: int = 5  #: … per background ray (released config: 5)
    surface_samples: int = 9  #: samples near the surface (released config: 9)
    surface_eps: float = 0.1  #: surface samples: std eps/3, clipped to ±eps (metres)
    other_eps: float = 0.05  #: how far behind another object's surface its rays are sampled
    bbox_scale: float = 0.2  #: 2-D boxes are enlarged by 20% for pixel sampling
    min_box_pixels: int = 10  #: objects whose 2-D box is at most this wide are skipped in a frame
    min_depth: float = 0.0  #: depth at or below is invalid
    max_depth: float = 8.0  #: the far bound of rays with invalid depth
    # association
    association: str = (
        "gt"  #: "gt": dataset ids as they are; "predicted": per-frame ids, associated
    )
    association_threshold: float = 0.5  #: fraction of a detection's points inside an object's box
    # bounds
    voxel_size: float = 0.01  #: point-cloud downsampling voxel (metres)
    min_extent: float = 0.1  #: each box extent is at least 10 cm
    # keyframes and training
    object_keyframe_every: int = 25
    background_keyframe_every: int = 50
    keyframe_buffer: int = 20
    window: int = 5  #: frames sampled per object step (its keyframes + the live frame)
    iters_per_frame: int = 20
    freeze_after: int | None = None  #: freeze objects unseen for this many frames (None: never)
    lr: float = 1e-3
    weight_decay: float = 0.013
    colour_weight: float = 5.0  #: λ1
    occupancy_weight: float = 10.0  #: λ2
    # outputs
    mesh_voxel: float = 0.02
    seed: int = 0
