"""vMAP's settings, with the paper's and the released configuration's defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal


@dataclass(frozen=True)
class FieldConfig:
    """The settings of one group of fields — the objects, or the background (in iMAP mode the one
    scene model) — gathered from :class:`VMapConfig`'s options by :meth:`VMapConfig.field_config`.
    The mapper reads every policy that differs between the groups from here."""

    name: Literal["objects", "background"]
    hidden: int  #: hidden width of each field
    capacity: int  #: the bank's first capacity (it grows)
    seed: int  #: the bank's initialisation seed
    rays: int  #: rays per member per training step
    stratified: int  #: free-space samples per ray (the others lie near the surface)
    whole_image: bool  #: draw rays from the whole image (else from the member's 2-D box)
    on_mask: float  #: the share of a member's rays drawn on its own mask pixels (else uniform)
    free_space: Literal["box", "ray"]  #: where the free-space samples go (see ``free_space``)
    unknown_free_margin: float | None  #: free space in front of unknown pixels (None: off)
    normalisation: Literal["anchored", "sized", "grow", "box"]  #: the field's coordinate frame
    scale: float  #: an "anchored" frame's scale, a "sized" frame's largest (m)
    box: Literal["obb", "aabb"]  #: the members' boxes
    voxel_size: float  #: point-cloud voxel of the members' bounds (m)
    keyframe_every: int  #: frames between a member's keyframes
    mesh_voxel: float  #: marching-cubes voxel (m)
    mesh_resolution: int  #: at most this many voxels along a box's longest side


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
    normalisation: Literal["anchored", "sized", "grow", "box"] = "sized"
    """Each field's coordinate frame x_field = (x - centre) / scale: "anchored" - fixed at the object's first box centre with scale object_scale / background_scale metres, so the field never moves in the world (as the released code's fixed obj_scale); "sized" - centred as "anchored", scale frame_size_factor x box_margin x the box's largest extent from that centre, at most object_scale, enlarged as the box grows with the field re-expressed in the larger frame (its surface does not move); "grow" - the box's centre and frame_growth x box_margin x its largest half extent, kept while the box stays inside it (re-fitted, and the field moved, only when the box leaves it); "box" - the current box's centre and box_margin x largest half extent, re-fitted whenever the box grows (earlier versions). docs/results.md has the ablation."""
    background_normalisation: Literal["box", "grow", "anchored", "sized"] = "box"
    """The background's (iMAP mode: the scene model's) frame, with the same choices; "box" keeps the scene-level results and held-out views of earlier versions (anchored at 5 m they were worse: scene completion 21.4 against 15.7 cm on default)."""
    object_scale: float = 1.0  # "anchored" frames: object coordinates / this (released obj_scale: 2.0; 1.0 measured better)
    background_scale: float = 5.0
    """with "anchored" frames: background coordinates / this (released bg_scale: 5.0)"""
    frame_size_factor: float = 6.0  # "sized" frames: half size / the box's reach from the centre
    frame_growth: float = 2.5  # "grow" frames: the frame's half size / the box's (room to grow)
    box_margin: float = 1.1  # frames are this much larger than the box's largest half extent
    object_rays: int = 120  # rays per object per step (paper: 120)
    background_rays: int = 1200  # background rays per step (paper: 1200)
    object_stratified: int = 1
    """free-space samples per object ray, see free_space (released config: 1)"""
    background_stratified: int = 5  # camera→surface samples per background ray (released config: 5)
    free_space: Literal["box", "ray"] = "box"
    """Where an object ray's stratified (free-space) samples go: "ray" - from the camera to just before the surface (the released code); "box" - only where the ray crosses the object's box (entry to the exit or the surface, whichever is first; rays with no depth: entry to exit), so the free space the object's field is meshed in is what they supervise."""
    surface_samples: int = 9  # samples near the surface per ray (released config: 9)
    surface_eps: float = 0.1  # surface samples: std eps/3, clipped to ±eps (metres)
    other_eps: float = 0.05  # how far behind another object's surface its rays are sampled (m)
    bbox_scale: float = 0.2  # 2-D boxes are enlarged by 20% for pixel sampling
    object_mask_share: float = 0.0
    """the share of each object's rays per step drawn on the object's own mask pixels in its enlarged 2-D box (the first of 8 uniform candidates that is the object's; vmap_slam.keyframes.KeyframeStore.sample), the rest uniform in the box; 0: all uniform in the box (the released code)."""
    min_box_pixels: int | None = None
    """Objects whose 2-D box is at most this many pixels wide are not trained on in that frame (and get no field until a frame shows them larger); None: the released code's 10 px at Replica's 1200-pixel width, scaled to the frame's width (3 px at 320)."""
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
    object_keyframe_new_surface: float = 0.0  # a frame also becomes an object's keyframe when at least this share of the 2 cm voxels its points occupy lie on surface none of the object's keyframes observed (vmap_slam.keyframes.SurfaceCoverage), so a surface seen only between two periodic keyframes is kept; 0: every --object-keyframe-every frames only (the paper)
    keyframe_buffer: int = 20  # keyframes kept per object, pruned at random but the latest two
    window: int = 5  # frames sampled per object step: its latest keyframes + the live frame
    keyframe_window: Literal["latest", "spread"] = "latest"
    """which keyframes a step's window holds besides the live frame: "latest" - the last window - 1 (the released code); "spread" - the last one and window - 2 others drawn at random from the buffer at every step, so every keyframe kept is trained on now and then."""
    iters_per_frame: int = 20  # vectorised training steps per incoming frame
    refine_steps: int = 0
    """steps over all keyframes after the last frame (0: none; timed in the summary)"""
    freeze_after: int | None = None  # freeze objects unseen for this many frames (None: never)
    lr: float = 1e-3  # AdamW learning rate (released config: 1e-3)
    weight_decay: float = 0.013  # AdamW weight decay (released config: 0.013)
    colour_weight: float = 5.0  # λ1: weight of the colour loss
    occupancy_weight: float = 10.0  # λ2: weight of the occupancy loss
    unknown_free_margin: float | None = 0.05
    """on object rays of unknown instance (mask borders), the opacity reached more than this many metres in front of the observed depth is penalised like the occupancy loss (the space in front of the first surface is free, whoever's surface it is); None: no loss on them but depth (the released code)."""
    unknown_free_guard: int = 0  # pixels: end the free space in front of a pixel of unknown instance unknown_free_margin in front of the nearest depth within this many pixels (a 3 x 3 window at 1) instead of its own, so a thin object beside a mask border (a chair leg in front of the floor) is not carved; 0: the pixel's own depth (the default: the guard measured worse, docs/results.md)
    depth_on_unknown: bool = True  # apply the depth loss on pixels of unknown instance (mask borders) too, as the released code does; their depth may be another object's or the background's
    mesh_voxel: float = 0.02  # marching-cubes voxel for object meshes (m; background: 2×)
    mesh_box_scale: float = 1.05  # object meshes are extracted in the object's box scaled by this (room for the field beyond the observed points)
    mesh_cavities: Literal["keep", "fill", "fill-scene"] = "keep"
    """hollows inside an object's mesh: "keep"; "fill" - free space that the object's occupancy encloses counts as occupied; "fill-scene" - also what it encloses together with the background's occupied space (a hollow open only into the floor it stands on)."""
    mesh_keep_near: float = 0.075  # keep only the faces of an object's mesh whose centre lies within this many metres of a point observed on the object (its merged depth points, 1 cm voxels): surfaces the field puts farther from every observation are guesses about unseen space (7.5 cm: the default trades some completion of unseen parts for accuracy, docs/results.md); 0: keep every face
    mesh_free_space: float = 0.0  # cut the faces of an object's mesh that a kept frame's depth shows to be free space: a face whose centre lies this many metres or more in front of the observed depth around its pixel (3x3 pixels, all valid) in some frame the map keeps (batchfield.mesh.cut_faces_seen_through); space no frame saw is kept; 0: off
    tracking: Literal["none", "odometry"] = "none"
    """where the camera poses come from: "none" - the sequence's own (ground truth or --data.poses); "odometry" - tracked from the RGB-D frames themselves (frame-to-keyframe RGB-D odometry on Open3D's tensor pipeline refined frame-to-model, vmap_slam.tracking), the first frame at the sequence's pose (or the identity when it has none)."""
    tracking_keyframe_distance: float = 0.1  # --tracking odometry: metres the camera moves from its keyframe before the frame becomes the next one
    tracking_keyframe_angle: float = 10.0  # --tracking odometry: degrees the camera turns from its keyframe before the frame becomes the next one
    tracking_method: Literal["hybrid", "point-to-plane", "intensity"] = "hybrid"
    """--tracking odometry: Open3D's odometry objective - "hybrid" (photometric and geometric), "point-to-plane" (depth only), "intensity" (colour only)."""
    tracking_pose_graph: bool = True
    """--tracking odometry: at the end of the sequence, optimise a pose graph over the keyframes with loop closures (vmap_slam.tracking.Tracker.optimise); its trajectory is written next to the online one (trajectory.json optimised_poses, summary.json tracking.pose_graph). The map keeps the online poses it was built with."""
    tracking_motion: Literal["constant-velocity", "none"] = "constant-velocity"
    """--tracking odometry: where the odometry starts from - "constant-velocity" (the previous frame's pose moved on by the last frame-to-frame motion), "none" (the previous frame's pose)."""
    tracking_model: int = 20  # --tracking odometry: keyframes in the local model that each frame's pose is refined against (frame-to-model point-to-plane ICP on their fused points, vmap_slam.tracking); 0: frame-to-keyframe odometry alone
    tracking_noise_weights: bool = False  # --tracking odometry: in the frame-to-model ICP, weight each point by 1 / sigma(z)^2 with a depth camera's sigma(z) ~ max(z, 1 m)^2 (vmap_slam.tracking.point_to_plane_icp); off: every point alike (Open3D's ICP)
    tracking_noise_weights_beyond: float | None = 3.5
    """--tracking odometry: without --tracking-noise-weights, weight so the points of the frames whose median valid depth lies beyond this many metres (a large space, where most of the frame is far and noisy; vmap_slam.tracking.FAR_DEPTH); None: never."""
    tracking_smooth_depth: int = 2
    """--tracking odometry: pixels - the frame-to-model ICP takes each frame's points from its depth smoothed over this radius, averaging only the neighbours within 3 sigma(z) of a pixel's depth, sigma(z) the noise the frame's own depth shows (so edges stay and a depth image without noise is left as it is; vmap_slam.tracking.smooth_depth; 2: a 5 x 5 window); 0: the raw depth."""
    seed: int = 0  # seeds model initialisation and all sampling

    def __post_init__(self) -> None:
        """Reject values that make no sense, naming the setting and its ``vmap-slam`` flag."""

        def bad(name: str, why: str) -> ValueError:
            return ValueError(
                f"--{name.replace('_', '-')} ({name}) {why}, got {getattr(self, name)!r}"
            )

        for name, allowed in (
            ("mode", ("vmap", "imap")),
            ("association", ("gt", "predicted")),
            ("free_space", ("ray", "box")),
            ("mesh_cavities", ("keep", "fill", "fill-scene")),
            ("tracking", ("none", "odometry")),
            ("keyframe_window", ("latest", "spread")),
            ("tracking_method", ("hybrid", "point-to-plane", "intensity")),
            ("tracking_motion", ("constant-velocity", "none")),
            ("box", ("obb", "aabb")),
            ("background_box", ("obb", "aabb")),
            ("normalisation", ("anchored", "sized", "grow", "box")),
            ("background_normalisation", ("anchored", "sized", "grow", "box")),
        ):
            if getattr(self, name) not in allowed:
                raise bad(name, f"must be one of {allowed}")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or value is None or isinstance(value, str):
                continue
            if isinstance(value, float) and not math.isfinite(value):
                raise bad(f.name, "must be a finite number")
        at_least = {
            "imap_hidden": 1,
            "object_hidden": 1,
            "background_hidden": 1,
            "num_layers": 1,
            "object_rays": 1,
            "background_rays": 1,
            "object_stratified": 0,
            "background_stratified": 0,
            "surface_samples": 0,
            "min_box_pixels": 0,
            "min_points": 1,
            "object_keyframe_every": 1,
            "background_keyframe_every": 1,
            "keyframe_buffer": 2,
            "window": 1,
            "iters_per_frame": 0,  # (0: observe only, no training)
            "refine_steps": 0,
            "freeze_after": 0,
        }
        for name, low in at_least.items():
            value = getattr(self, name)
            if value is not None and value < low:
                raise bad(name, f"must be >= {low}")
        if self.object_stratified + self.surface_samples < 1:
            raise bad("surface_samples", "plus --object-stratified must give at least one sample")
        if self.background_stratified + self.surface_samples < 1:
            raise bad(
                "surface_samples", "plus --background-stratified must give at least one sample"
            )
        for name in (
            "occupancy_scale",
            "object_scale",
            "background_scale",
            "box_margin",
            "surface_eps",
            "max_depth",
            "voxel_size",
            "min_extent",
            "lr",
            "mesh_voxel",
            "tracking_keyframe_distance",
            "tracking_keyframe_angle",
        ):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if isinstance(self.tracking_model, bool) or not (
            isinstance(self.tracking_model, int) and self.tracking_model >= 0
        ):
            raise bad("tracking_model", "must be an int >= 0 keyframes (0: off)")
        if isinstance(self.tracking_smooth_depth, bool) or not (
            isinstance(self.tracking_smooth_depth, int) and self.tracking_smooth_depth >= 0
        ):
            raise bad("tracking_smooth_depth", "must be an int >= 0 pixels (0: off)")
        if self.tracking_noise_weights_beyond is not None and not (
            self.tracking_noise_weights_beyond > 0
        ):
            raise bad("tracking_noise_weights_beyond", "must be > 0 metres (or None: never)")
        if not 0 <= self.object_mask_share <= 1:
            raise bad("object_mask_share", "must be a share in [0, 1] (0: uniform in the box)")
        if not 0 <= self.object_keyframe_new_surface <= 1:
            raise bad("object_keyframe_new_surface", "must be a share in [0, 1] (0: off)")
        for name in ("other_eps", "bbox_scale", "min_depth", "box_hysteresis", "weight_decay"):
            if not getattr(self, name) >= 0:
                raise bad(name, "must be >= 0")
        if not 0 < self.association_threshold <= 1:
            raise bad("association_threshold", "must be in (0, 1]")
        if not self.min_depth < self.max_depth:
            raise bad("min_depth", f"must be below --max-depth ({self.max_depth})")
        if self.unknown_free_margin is not None and not self.unknown_free_margin >= 0:
            raise bad("unknown_free_margin", "must be >= 0 (or None: off)")
        if self.unknown_free_guard < 0:
            raise bad("unknown_free_guard", "must be >= 0 pixels")
        if not self.mesh_keep_near >= 0:
            raise bad("mesh_keep_near", "must be >= 0 metres (0: keep every face)")
        if not (self.mesh_free_space >= 0 and math.isfinite(self.mesh_free_space)):
            raise bad("mesh_free_space", "must be a finite number >= 0 metres (0: off)")
        if not self.mesh_box_scale >= 1:
            raise bad("mesh_box_scale", "must be >= 1 (a mesh box at least as large as the box)")
        if not self.frame_size_factor >= 1:
            raise bad("frame_size_factor", "must be >= 1 (a frame at least as large as the box)")
        if not self.frame_growth >= 1:
            raise bad("frame_growth", "must be >= 1 (a frame at least as large as the box)")
        if self.colour_weight < 0 or self.occupancy_weight < 0:
            raise bad(
                "colour_weight" if self.colour_weight < 0 else "occupancy_weight", "must be >= 0"
            )

    def field_config(self, group: Literal["objects", "background"]) -> FieldConfig:
        """The settings of the objects' fields or of the background's (iMAP mode: the scene
        model's), from the options of that group; the background's free space is always the
        whole ray and it has no free-space loss on unknown pixels (both are object policies)."""
        if group == "objects":
            return FieldConfig(
                name="objects",
                hidden=self.object_hidden,
                capacity=8,
                seed=self.seed,
                rays=self.object_rays,
                stratified=self.object_stratified,
                whole_image=False,
                on_mask=self.object_mask_share,
                free_space=self.free_space,
                unknown_free_margin=self.unknown_free_margin,
                normalisation=self.normalisation,
                scale=self.object_scale,
                box=self.box,
                voxel_size=self.voxel_size,
                keyframe_every=self.object_keyframe_every,
                mesh_voxel=self.mesh_voxel,
                mesh_resolution=128,
            )
        if group == "background":
            return FieldConfig(
                name="background",
                hidden=self.imap_hidden if self.mode == "imap" else self.background_hidden,
                capacity=1,
                seed=self.seed + 1,
                rays=self.background_rays,
                stratified=self.background_stratified,
                whole_image=True,
                on_mask=0.0,
                free_space="ray",
                unknown_free_margin=None,
                normalisation=self.background_normalisation,
                scale=self.background_scale,
                box=self.background_box,
                voxel_size=self.voxel_size * 5,
                keyframe_every=self.background_keyframe_every,
                mesh_voxel=self.mesh_voxel * 2,
                mesh_resolution=160,
            )
        raise ValueError(f"no field group {group!r} (objects or background)")
