"""Camera tracking for ``vmap-slam run --tracking odometry``: the pose of every frame from the
RGB-D stream itself, so a sequence needs no poses from elsewhere.

Each frame is registered to the current *keyframe* by Open3D's multi-scale RGB-D odometry on its
tensor pipeline (``open3d.t.pipelines.odometry``: by default the hybrid photometric + geometric
objective, ``tracking_method``; three pyramid levels of 20, 10 and 5 iterations), starting from
a prediction of the frame's pose relative to that keyframe: with the default constant-velocity
motion model (``tracking_motion``), the previous frame's pose moved on by the last frame-to-frame
motion; with ``"none"``, the previous frame's pose itself. The odometry's coarse-to-fine search
converges only from a start within a few centimetres of the answer, so a camera that moves a few
centimetres per frame needs the prediction. The keyframe moves on to the current frame once the
camera has moved more than ``tracking_keyframe_distance`` metres or turned more than ``tracking_keyframe_angle``
degrees away from it, so the error grows only at keyframe changes, not at every frame. The first
frame's pose is the sequence's own where it has one (the map is then in the dataset's world frame
and comparable with its ground truth), else the identity.

With ``tracking_model`` > 0 (the default, 20) the odometry's pose is then refined
**frame-to-model**: the frame's points (from its depth smoothed by :func:`smooth_depth` over
``tracking_smooth_depth`` pixels, :data:`SMOOTH_RADIUS`; one per voxel of
:data:`MODEL_SOURCE_VOXEL`) are registered by point-to-plane ICP with a Tukey kernel (Open3D's
tensor ``registration.icp``, correspondences within :data:`MODEL_DISTANCE`, kernel scale
:data:`MODEL_ROBUST`, at most :data:`MODEL_ITERATIONS` iterations) to a local model: the points
of the last ``tracking_model`` keyframes (from their depth smoothed likewise) at their (refined)
poses, with the normals estimated once per keyframe, fused in the world frame on voxels of
:data:`MODEL_VOXEL` (:func:`voxel_mean`). The smoothing matters where depth is noisy: without it
a far, noisy frame's points are one per pixel and so are the model's, and the ICP creeps
towards its start over many iterations instead of converging. The refinement is kept where at
least :data:`MODEL_MIN_FITNESS` of the frame's points find a model point and it moves the pose
by less than :data:`MODEL_MAX_STEP`; the keyframe test then uses the refined pose. The model
holds more of the scene than one keyframe, seen from several places, so the error no longer
grows at every change of keyframe.
With ``noise_weights`` the ICP is :func:`point_to_plane_icp` instead, each point weighted by a
depth camera's ``1 / sigma(z)^2`` (``sigma`` ∝ ``max(z, 1 m)^2``); with ``weights_beyond`` (the
default, :data:`FAR_DEPTH`) so is every frame whose median valid depth lies beyond that many
metres (a large space, where most of a frame is far and its noise several times the ICP's
kernel), counted in :attr:`Tracker.weighted`.

A frame the odometry cannot register (no valid depth, or too little overlap: Open3D raises, or
finds no correspondence) takes the predicted pose and is counted in :attr:`Tracker.lost`; the
keyframe stays (the lost frame's image is no reference), the motion model predicts no motion until
a frame is registered again, and after more than :data:`LOST_PATIENCE` lost frames in a row the
current frame becomes the keyframe.

At the end of a sequence, :meth:`Tracker.optimise` optimises a pose graph over the keyframes, with
loop closures between keyframes that are near in space but not in time.

Open3D is an optional dependency (``pip install 'batchfield[baselines]'`` or ``open3d-cpu``),
loaded as the TSDF-Fusion baseline loads it (:func:`vmap_slam.baselines.open3d_module`): without
it ``--tracking odometry`` stops before any work with a one-line message.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

import batchfield as bf

from .baselines import open3d_module
from .data.frames import Frame
from .trajectory import rotation_matrix

__all__ = [
    "FAR_DEPTH",
    "LOST_PATIENCE",
    "MODEL_DISTANCE",
    "MODEL_ITERATIONS",
    "MODEL_SOURCE_VOXEL",
    "MODEL_VOXEL",
    "SMOOTH_RADIUS",
    "SMOOTH_SIGMAS",
    "Tracker",
    "depth_noise_scale",
    "point_to_plane_icp",
    "rotation_angle",
    "smooth_depth",
    "voxel_mean",
]

#: metres: frames whose median valid depth lies beyond this are registered to the local model
#: with the depth-noise weights (``Tracker(weights_beyond=...)``, ``--tracking-noise-weights-beyond``)
FAR_DEPTH = 3.5
#: lost frames in a row after which the current frame becomes the keyframe (the camera has moved
#: too far from the last one for the odometry to find it again)
LOST_PATIENCE = 3
#: metres within which two registered pixels count as the same point (the pose graph's
#: information matrices and its pruning of loop closures)
LOOP_INLIER_DISTANCE = 0.03
#: metres: the local model's voxels (one fused point and normal per voxel)
MODEL_VOXEL = 0.02
#: metres: the frame's points registered to the model are taken one per voxel of this size
MODEL_SOURCE_VOXEL = 0.04
#: metres within which a frame's point and a model point correspond in the frame-to-model ICP
MODEL_DISTANCE = 0.03
#: metres: a refinement that moves the pose farther than this is not kept (a wrong convergence)
MODEL_MAX_STEP = 0.05
#: the share of the frame's points that must find a model point for a refinement to be kept
MODEL_MIN_FITNESS = 0.5
#: metres: the scale of the frame-to-model ICP's Tukey kernel (0: plain least squares)
MODEL_ROBUST = 0.01
#: the frame-to-model ICP's most iterations
MODEL_ITERATIONS = 15
#: pixels: the radius of the edge-preserving depth smoothing before the frame-to-model ICP
#: (``Tracker(smooth=...)``, ``--tracking-smooth-depth``; 2: a 5 x 5 window)
SMOOTH_RADIUS = 2
#: a pixel's neighbours whose depth lies within this many times the frame's estimated depth
#: noise ``sigma(z)`` of its own are averaged into it (:func:`smooth_depth`)
SMOOTH_SIGMAS = 3.0


def voxel_mean(
    points: np.ndarray, voxel: float, values: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The mean of ``points`` ``[P, 3]`` in each occupied voxel of ``voxel`` metres, and the sum
    of ``values`` ``[P, C]`` there (or None): ``([V, 3], [V, C] | None)``, voxels in key order."""
    if len(points) == 0:
        return points.reshape(0, 3), None if values is None else values.reshape(0, values.shape[1])
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    means = np.stack([np.bincount(inverse, points[:, i]) for i in range(3)], axis=1)
    means /= counts[:, None]
    if values is None:
        return means, None
    sums = np.stack([np.bincount(inverse, values[:, i]) for i in range(values.shape[1])], axis=1)
    return means, sums


def depth_noise_scale(depth: np.ndarray) -> float:
    """The depth noise a depth image ``[H, W]`` (metres, 0 where invalid) shows, as ``c`` in
    ``sigma(z) = c * max(z, 1 m)^2`` (a depth camera's noise grows as z^2): a robust estimate
    from the second differences along its rows, ``1.4826 * median(|d[u-1] - 2 d[u] + d[u+1]|)
    / sqrt(6)`` with each difference divided by ``max(z, 1)^2`` (a plane's second difference
    is 0 and one of white noise has ``sqrt(6) sigma``; the median ignores depth edges and
    curved surfaces, a small share of the pixels). 0 where no three valid pixels are in a row.

    Example::

        >>> rng = np.random.default_rng(0)
        >>> plane = np.tile(2.0 + 0.01 * np.arange(200), (100, 1))
        >>> depth_noise_scale(plane) < 1e-9
        True
        >>> noisy = plane + 0.004 * np.maximum(plane, 1) ** 2 * rng.normal(size=plane.shape)
        >>> round(depth_noise_scale(noisy), 3)
        0.004
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth_noise_scale: depth must be [H, W], got shape {tuple(d.shape)}")
    left, mid, right = d[:, :-2], d[:, 1:-1], d[:, 2:]
    valid = (left > 0) & (mid > 0) & (right > 0)
    if not valid.any():
        return 0.0
    second = np.abs(left - 2 * mid + right)[valid] / np.maximum(mid[valid], 1.0) ** 2
    return float(1.4826 * np.median(second) / math.sqrt(6.0))


def smooth_depth(
    depth: np.ndarray, radius: int = SMOOTH_RADIUS, tolerance: float | None = None
) -> np.ndarray:
    """Edge-preserving smoothing of a depth image ``[H, W]`` (metres, 0 where invalid): each
    valid pixel becomes the mean of the valid pixels in its ``(2 radius + 1)^2`` window whose
    depth lies within ``tolerance * max(z, 1)^2`` metres of its own depth ``z`` (itself
    included), so a surface's noise is averaged and a depth edge is not. ``tolerance`` None:
    :data:`SMOOTH_SIGMAS` times the image's own :func:`depth_noise_scale`, so an image without
    noise is left (nearly) as it is and a noisy one is averaged over its noise. Invalid pixels
    stay 0; ``radius`` 0 (or a tolerance of 0) returns a float64 copy.

    Example::

        >>> d = np.array([[1.0, 1.002, 3.0], [0.0, 0.998, 3.0]])
        >>> smooth_depth(d, 1, 0.005).round(3).tolist()
        [[1.0, 1.0, 3.0], [0.0, 1.0, 3.0]]
    """
    if isinstance(radius, bool) or not isinstance(radius, int) or radius < 0:
        raise ValueError(f"smooth_depth: radius must be an int >= 0 pixels, got {radius!r}")
    if tolerance is not None and not tolerance >= 0:
        raise ValueError(f"smooth_depth: tolerance must be >= 0 metres, got {tolerance!r}")
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"smooth_depth: depth must be [H, W], got shape {tuple(d.shape)}")
    valid = d > 0
    if tolerance is None:
        tolerance = SMOOTH_SIGMAS * depth_noise_scale(d)
    if radius == 0 or tolerance == 0:
        return np.where(valid, d, 0.0)
    band = tolerance * np.maximum(d, 1.0) ** 2
    height, width = d.shape
    padded = np.pad(np.where(valid, d, 0.0), radius)
    padded_valid = np.pad(valid, radius)
    total = np.zeros_like(d)
    count = np.zeros_like(d)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            near = padded[dy : dy + height, dx : dx + width]
            take = padded_valid[dy : dy + height, dx : dx + width] & (np.abs(near - d) < band)
            total += np.where(take, near, 0.0)
            count += take
    return np.where(valid, total / np.maximum(count, 1.0), 0.0)


def point_to_plane_icp(
    points: np.ndarray,
    weights: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    tree: Any,
    start: np.ndarray,
    distance: float,
    robust: float,
    iterations: int = 15,
) -> tuple[np.ndarray, float]:
    """Weighted point-to-plane ICP: the rigid transform that puts ``points`` ``[P, 3]`` on the
    model's planes (``model_points`` / unit ``model_normals`` ``[M, 3]``, ``tree`` a
    :class:`scipy.spatial.cKDTree` of the points), from ``start`` ``[4, 4]``.

    Each iteration pairs every transformed point with its nearest model point within
    ``distance`` metres and takes one Gauss-Newton step on ``sum_i w_i rho(n_i . (T p_i - m_i))``,
    with ``w_i`` = ``weights`` and ``rho`` Tukey's biweight of scale ``robust`` metres (0: least
    squares); it stops after ``iterations`` or once the step is below 1e-7. Returns ``(transform,
    fitness)``, fitness the share of ``points`` paired in the last iteration (0, and ``start``,
    where fewer than 6 were).
    """
    transform = np.array(start, np.float64)
    fitness = 0.0
    for _ in range(iterations):
        moved = points @ transform[:3, :3].T + transform[:3, 3]
        gap, nearest = tree.query(moved, distance_upper_bound=distance, workers=-1)
        paired = gap < distance
        if paired.sum() < 6:
            return np.array(start, np.float64), 0.0
        fitness = float(paired.mean())
        q, n = moved[paired], model_normals[nearest[paired]]
        residual = ((q - model_points[nearest[paired]]) * n).sum(axis=1)
        w = weights[paired]
        if robust > 0:
            u = residual / robust
            w = w * np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        jacobian = np.hstack([np.cross(q, n), n])  # d residual / d (rotation vector, translation)
        hessian = (jacobian * w[:, None]).T @ jacobian + 1e-12 * np.eye(6)
        try:
            delta = np.linalg.solve(hessian, -(jacobian * w[:, None]).T @ residual)
        except np.linalg.LinAlgError:
            break
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = rotation_matrix(delta[:3]), delta[3:]
        transform = step @ transform
        if np.linalg.norm(delta) < 1e-7:
            break
    return transform, fitness


def rotation_angle(transform: np.ndarray) -> float:
    """The rotation angle of a rigid ``[4, 4]`` transform, in degrees."""
    cos = (float(np.trace(transform[:3, :3])) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


class Tracker:
    """Frame-to-keyframe RGB-D odometry (see the module docstring).

    Args:
        camera: the sequence's :class:`~batchfield.rays.PinholeCamera`.
        min_depth, max_depth: depth at or below ``min_depth`` is invalid; the odometry ignores
            depth beyond ``max_depth`` (metres).
        keyframe_distance: metres of motion from the keyframe after which the frame becomes the
            next keyframe.
        keyframe_angle: degrees of rotation from the keyframe, likewise.
        method: the odometry objective: ``"hybrid"``, ``"point-to-plane"`` or ``"intensity"``.
        motion: how the odometry's start is predicted: ``"constant-velocity"`` (the last
            frame-to-frame motion repeated) or ``"none"`` (the previous frame's pose).
        model: keyframes in the local model each pose is refined against (frame-to-model ICP);
            0: frame-to-keyframe odometry alone.
        noise_weights: weight each of the frame's points in that ICP by ``1 / sigma(z)^2``,
            ``sigma(z)`` ∝ ``max(z, 1 m)^2`` (a depth camera's noise), in
            :func:`point_to_plane_icp`; else Open3D's ICP, every point alike.
        weights_beyond: without ``noise_weights``, weight the points so in the frames whose
            median valid depth is beyond this many metres only (None: in none).
        smooth: pixels: the frame-to-model ICP takes every frame's and keyframe's points from
            its depth smoothed by :func:`smooth_depth` with this radius (0: the raw depth); the
            odometry always sees the raw depth.

    Example::

        tracker = Tracker(reader.camera, 0.0, 8.0, 0.1, 10.0)
        for k in range(len(reader)):
            pose = tracker.track(reader[k], k)  # camera-to-world, OpenCV axes
    """

    def __init__(
        self,
        camera: Any,
        min_depth: float,
        max_depth: float,
        keyframe_distance: float = 0.1,
        keyframe_angle: float = 10.0,
        method: str = "hybrid",
        motion: str = "constant-velocity",
        model: int = 20,
        noise_weights: bool = False,
        weights_beyond: float | None = FAR_DEPTH,
        smooth: int = SMOOTH_RADIUS,
    ) -> None:
        o3d = open3d_module("--tracking odometry")
        self._o3d = o3d
        self.camera = camera
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.keyframe_distance, self.keyframe_angle = keyframe_distance, keyframe_angle
        self._pinhole = torch.tensor(
            [camera.fx, camera.fy, camera.cx, camera.cy], dtype=torch.float64
        )
        self._intrinsics = o3d.core.Tensor(
            np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]]),
            o3d.core.float64,
        )
        odometry = o3d.t.pipelines.odometry
        self._criteria = [odometry.OdometryConvergenceCriteria(i) for i in (20, 10, 5)]
        methods = {
            "point-to-plane": odometry.Method.PointToPlane,
            "hybrid": odometry.Method.Hybrid,
            "intensity": odometry.Method.Intensity,
        }
        if method not in methods:
            raise ValueError(f"tracking method must be one of {sorted(methods)}, got {method!r}")
        self.method = method
        self._method = methods[method]
        if motion not in ("constant-velocity", "none"):
            raise ValueError(
                f"tracking motion must be 'constant-velocity' or 'none', got {motion!r}"
            )
        self.motion = motion
        if isinstance(model, bool) or not isinstance(model, int) or model < 0:
            raise ValueError(f"tracking model must be an int >= 0 keyframes, got {model!r}")
        self.model = model
        self._clouds: deque = deque(maxlen=max(model, 1))  #: the model's keyframes' world points
        self.noise_weights = bool(noise_weights)
        if weights_beyond is not None and not (
            isinstance(weights_beyond, (int, float)) and weights_beyond > 0
        ):
            raise ValueError(
                f"tracking weights_beyond must be > 0 metres or None, got {weights_beyond!r}"
            )
        self.weights_beyond = None if weights_beyond is None else float(weights_beyond)
        if isinstance(smooth, bool) or not isinstance(smooth, int) or smooth < 0:
            raise ValueError(f"tracking smooth must be an int >= 0 pixels, got {smooth!r}")
        self.smooth = smooth
        #: ``(the frame, its smoothed depth)`` of the last frame whose points were taken
        self._smoothed: tuple[Frame, np.ndarray] | None = None
        self._model: Any = None  #: the local model (an Open3D point cloud with normals)
        #: the model as ``(points, unit normals, their k-d tree)`` for the weighted ICP (built
        #: when a frame first needs it after the model changed)
        self._model_arrays: tuple[np.ndarray, np.ndarray, Any] | None = None
        self._fused: tuple[np.ndarray, np.ndarray] | None = None  #: the model's points, normals
        self.refined = 0  #: frames whose pose the frame-to-model ICP refined
        self.weighted = 0  #: of the frames refined, those whose ICP used the depth-noise weights
        self.keyframe: int | None = None  #: the keyframe's position in the sequence
        self.keyframe_pose = np.eye(4)  #: its camera-to-world pose (estimated)
        self.relative = np.eye(4)  #: the last frame's pose in the keyframe's camera frame
        self.velocity = np.eye(4)  #: the last frame-to-frame motion (in the earlier camera's frame)
        self.lost = 0  #: frames the odometry could not register
        self.lost_run = 0  #: of them, those since the last frame it registered
        self._keyframe_image: Any = None
        #: every keyframe so far: ``[position, pose, parent keyframe's position or None, pose in
        #: the parent's camera frame, whether the odometry registered it to the parent]``
        self.keyframes: list[list] = []
        #: every frame tracked: ``[position, its keyframe's position, its pose in that keyframe's
        #: camera frame]`` (a keyframe's own entry: itself and the identity)
        self.trail: list[list] = []

    @classmethod
    def from_config(cls, camera: Any, cfg: Any) -> Tracker:
        """The tracker ``vmap-slam run`` builds from a :class:`~vmap_slam.config.VMapConfig`'s
        ``min_depth``, ``max_depth`` and ``tracking_*`` settings."""
        return cls(
            camera,
            cfg.min_depth,
            cfg.max_depth,
            cfg.tracking_keyframe_distance,
            cfg.tracking_keyframe_angle,
            cfg.tracking_method,
            cfg.tracking_motion,
            cfg.tracking_model,
            cfg.tracking_noise_weights,
            cfg.tracking_noise_weights_beyond,
            cfg.tracking_smooth_depth,
        )

    def _image(self, frame: Frame) -> Any:
        o3d = self._o3d
        depth = np.where(frame.depth > self.min_depth, frame.depth, 0.0).astype(np.float32)
        return o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(np.ascontiguousarray(frame.rgb)),
            o3d.t.geometry.Image(np.ascontiguousarray(depth)),
        )

    def track(self, frame: Frame, k: int, first_pose: np.ndarray | None = None) -> np.ndarray:
        """The camera-to-world pose of ``frame``, the ``k``-th of the sequence (``[4, 4]``,
        float64). The first frame tracked takes ``first_pose`` (default: the identity)."""
        image = self._image(frame)
        if self.keyframe is None:
            pose = np.eye(4) if first_pose is None else np.asarray(first_pose, np.float64)
            self.keyframes.append([k, pose.copy(), None, np.eye(4), True])
            self._set_keyframe(k, image, pose)
            self._add_to_model(frame, pose)
            self.trail.append([k, k, np.eye(4)])
            return pose.copy()
        o3d = self._o3d
        previous = self.relative
        predicted = previous @ self.velocity if self.motion == "constant-velocity" else previous
        try:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                image,
                self._keyframe_image,
                self._intrinsics,
                o3d.core.Tensor(predicted),
                1.0,
                self.max_depth,
                self._criteria,
                self._method,
            )
            relative = result.transformation.numpy().astype(np.float64)
            ok = float(result.fitness) > 0.0 and bool(np.isfinite(relative).all())
        except RuntimeError:  # (Open3D: no valid depth, no correspondence)
            relative, ok = predicted, False
        if ok:
            relative = self._refine(frame, relative)
            self.velocity = np.linalg.inv(previous) @ relative
            self.lost_run = 0
        else:
            self.lost += 1
            self.lost_run += 1
            relative, self.velocity = predicted, np.eye(4)
        self.relative = relative
        pose = self.keyframe_pose @ relative
        far = np.linalg.norm(relative[:3, 3]) > self.keyframe_distance
        moved = far or rotation_angle(relative) > self.keyframe_angle
        if (ok and moved) or self.lost_run > LOST_PATIENCE:
            self.keyframes.append([k, pose.copy(), self.keyframe, relative.copy(), ok])
            self._set_keyframe(k, image, pose)
            self._add_to_model(frame, pose)
            self.lost_run = 0
        self.trail.append([k, self.keyframe, self.relative.copy()])
        return pose

    # ------------------------------------------------------------------ the local model
    def _points(self, frame: Frame, voxel: float) -> np.ndarray:
        """The frame's back-projected points ``[P, 3]`` (camera frame) from its depth smoothed
        with radius :attr:`smooth`, one per voxel of ``voxel`` metres (their mean)."""
        if self._smoothed is None or self._smoothed[0] is not frame:
            self._smoothed = (frame, smooth_depth(frame.depth, self.smooth))
        depth = self._smoothed[1]
        v, u = np.nonzero((depth > self.min_depth) & (depth < self.max_depth))
        rays = bf.rays.pinhole_directions(
            self._pinhole, torch.from_numpy(u), torch.from_numpy(v)
        ).numpy()
        return voxel_mean(rays * depth[v, u, None], voxel)[0]

    def _add_to_model(self, frame: Frame, pose: np.ndarray) -> None:
        """Put a new keyframe's points and normals (at ``pose``) into the local model, the
        oldest keyframe's out."""
        if self.model == 0:
            return
        o3d = self._o3d
        points = self._points(frame, MODEL_VOXEL)
        if len(points) < 10:
            return
        # normals once per keyframe, on its own points (the model's fuse them)
        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
        cloud.estimate_normals(max_nn=20, radius=3 * MODEL_VOXEL)
        normals = cloud.point.normals.numpy().astype(np.float64)
        rotation, translation = pose[:3, :3], pose[:3, 3]
        self._clouds.append((points @ rotation.T + translation, normals @ rotation.T))
        fused, fused_normals = voxel_mean(
            np.concatenate([c[0] for c in self._clouds]),
            MODEL_VOXEL,
            np.concatenate([c[1] for c in self._clouds]),
        )
        length = np.linalg.norm(fused_normals, axis=1)
        keep = length > 1e-6  # (normals of opposite signs cancel: no plane there)
        if keep.sum() < 10:
            self._model = self._model_arrays = None
            return
        points, normals = fused[keep], fused_normals[keep] / length[keep, None]
        model = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
        model.point.normals = o3d.core.Tensor(normals.astype(np.float32))
        self._model = model
        self._model_arrays = None
        self._fused = (points, normals)

    def _refine(self, frame: Frame, relative: np.ndarray) -> np.ndarray:
        """The odometry's ``relative`` pose refined against the local model (unchanged where
        the model is off or empty, or the ICP is not kept; see the module docstring)."""
        if self._model is None:
            return relative
        points = self._points(frame, MODEL_SOURCE_VOXEL)
        if len(points) < 10:
            return relative
        start = self.keyframe_pose @ relative
        weighted = self.noise_weights or (
            self.weights_beyond is not None
            and float(np.median(frame.depth[frame.depth > self.min_depth])) > self.weights_beyond
        )
        if weighted:
            if self._model_arrays is None and self._fused is not None:
                self._model_arrays = (*self._fused, cKDTree(self._fused[0]))
            assert self._model_arrays is not None
            # a depth camera's sigma(z) grows as z^2 (stereo, structured light); from 1 m on
            weights = 1.0 / np.maximum(points[:, 2], 1.0) ** 4
            pose, fitness = point_to_plane_icp(
                points, weights, *self._model_arrays, start, MODEL_DISTANCE, MODEL_ROBUST,
                MODEL_ITERATIONS,
            )  # fmt: skip
        else:
            o3d = self._o3d
            reg = o3d.t.pipelines.registration
            kernel = reg.robust_kernel.RobustKernel(
                reg.robust_kernel.RobustKernelMethod.TukeyLoss
                if MODEL_ROBUST > 0
                else reg.robust_kernel.RobustKernelMethod.L2Loss,
                MODEL_ROBUST if MODEL_ROBUST > 0 else 1.0,
            )
            source = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
            try:
                result = reg.icp(
                    source, self._model, MODEL_DISTANCE, o3d.core.Tensor(start),
                    reg.TransformationEstimationPointToPlane(kernel),
                    reg.ICPConvergenceCriteria(max_iteration=MODEL_ITERATIONS),
                )  # fmt: skip
            except RuntimeError:  # (Open3D: no correspondence at all)
                return relative
            pose = result.transformation.numpy().astype(np.float64)
            fitness = float(result.fitness)
        step = np.linalg.inv(start) @ pose
        if not (
            np.isfinite(pose).all()
            and fitness >= MODEL_MIN_FITNESS
            and np.linalg.norm(step[:3, 3]) < MODEL_MAX_STEP
        ):
            return relative
        self.refined += 1
        self.weighted += int(weighted)
        return np.linalg.inv(self.keyframe_pose) @ pose

    # ------------------------------------------------------------------ the pose graph
    def _register(self, source: Any, target: Any, init: np.ndarray) -> tuple[np.ndarray, float]:
        """``(source's pose in target's camera frame, fitness)``; fitness 0 where it failed."""
        o3d = self._o3d
        try:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                source, target, self._intrinsics, o3d.core.Tensor(init), 1.0, self.max_depth,
                self._criteria, self._method,
            )  # fmt: skip
        except RuntimeError:
            return init, 0.0
        transform = result.transformation.numpy().astype(np.float64)
        if not np.isfinite(transform).all():
            return init, 0.0
        return transform, float(result.fitness)

    def _information(self, source: Any, target: Any, transform: np.ndarray) -> np.ndarray:
        """The odometry's 6 x 6 information matrix of an edge; the identity (a weak edge) where
        Open3D finds no correspondence (it raises, or gives zeros), so no node is left without a
        constraint and the graph never stops a finished run."""
        o3d = self._o3d
        try:
            info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
                source.depth, target.depth, self._intrinsics, o3d.core.Tensor(transform),
                LOOP_INLIER_DISTANCE, 1.0, self.max_depth,
            )  # fmt: skip
        except RuntimeError:
            return np.eye(6)
        info = info.numpy().astype(np.float64)
        return info if np.isfinite(info).all() and info.any() else np.eye(6)

    def optimise(
        self,
        frames: Sequence[Frame],
        loop_distance: float = 0.3,
        loop_angle: float = 20.0,
        loop_fitness: float = 0.3,
    ) -> tuple[np.ndarray, dict]:
        """A pose graph over the keyframes: the optimised pose of every frame tracked, and what
        the graph held.

        Nodes are the keyframes at their tracked poses (the first one fixed); edges join each
        keyframe to the one it was registered to (information from the odometry's
        correspondences; a keyframe placed after lost frames gets a weak edge), and *loop
        closures* join keyframes that are not neighbours but whose tracked poses are within
        ``loop_distance`` metres and ``loop_angle`` degrees: the odometry registers the two
        again, from their tracked relative pose, and an edge is added where at least
        ``loop_fitness`` of the pixels correspond. Open3D's global optimisation (Levenberg-
        Marquardt with a line process that prunes loop closures that disagree with the rest)
        moves the keyframes; every other frame keeps its pose relative to its keyframe.

        ``frames`` is the sequence (the keyframes' images are read again from it).

        Returns:
            ``(poses [len(trail), 4, 4], {"keyframes", "loop_closures", "seconds"})``.
        """
        t0 = time.perf_counter()
        reg = self._o3d.pipelines.registration
        if not self.keyframes:
            return np.zeros((0, 4, 4)), {"keyframes": 0, "loop_closures": 0, "seconds": 0.0}
        node = {kf[0]: i for i, kf in enumerate(self.keyframes)}
        images = {kf[0]: self._image(frames[kf[0]]) for kf in self.keyframes}
        graph = reg.PoseGraph()
        for kf in self.keyframes:
            graph.nodes.append(reg.PoseGraphNode(kf[1]))
        for k, _, parent, relative, registered in self.keyframes[1:]:
            info = (
                self._information(images[k], images[parent], relative) if registered else np.eye(6)
            )
            graph.edges.append(reg.PoseGraphEdge(node[k], node[parent], relative, info, False))
        loops = 0
        for j, (kb, pose_b, *_) in enumerate(self.keyframes):
            for i, (ka, pose_a, *_) in enumerate(self.keyframes[: max(j - 2, 0)]):
                start = np.linalg.inv(pose_a) @ pose_b
                if (
                    np.linalg.norm(start[:3, 3]) > loop_distance
                    or rotation_angle(start) > loop_angle
                ):
                    continue
                transform, fitness = self._register(images[kb], images[ka], start)
                if fitness < loop_fitness:
                    continue
                info = self._information(images[kb], images[ka], transform)
                graph.edges.append(reg.PoseGraphEdge(j, i, transform, info, True))
                loops += 1
        if loops:
            option = reg.GlobalOptimizationOption(
                max_correspondence_distance=LOOP_INLIER_DISTANCE,
                edge_prune_threshold=0.25,
                preference_loop_closure=1.0,
                reference_node=0,
            )
            with self._o3d.utility.VerbosityContextManager(self._o3d.utility.VerbosityLevel.Error):
                reg.global_optimization(
                    graph,
                    reg.GlobalOptimizationLevenbergMarquardt(),
                    reg.GlobalOptimizationConvergenceCriteria(),
                    option,
                )
        optimised = {kf[0]: np.asarray(graph.nodes[i].pose) for i, kf in enumerate(self.keyframes)}
        poses = np.stack([optimised[kf] @ relative for _, kf, relative in self.trail])
        stats = {
            "keyframes": len(self.keyframes),
            "loop_closures": loops,
            "seconds": time.perf_counter() - t0,
        }
        return poses, stats

    def _set_keyframe(self, k: int, image: Any, pose: np.ndarray) -> None:
        # (the velocity is a motion between two cameras: it holds across the change of keyframe)
        self.keyframe, self._keyframe_image = k, image
        self.keyframe_pose, self.relative = np.asarray(pose, np.float64).copy(), np.eye(4)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Plain values: the keyframe's position and pose, the last relative pose and motion, the
        counts."""
        return {
            "keyframe": self.keyframe,
            "keyframe_pose": self.keyframe_pose.tolist(),
            "relative": self.relative.tolist(),
            "velocity": self.velocity.tolist(),
            "lost": self.lost,
            "lost_run": self.lost_run,
            "refined": self.refined,
            "weighted": self.weighted,
            "keyframes": [
                [k, pose.tolist(), parent, relative.tolist(), registered]
                for k, pose, parent, relative, registered in self.keyframes
            ],
            "trail": [[k, kf, relative.tolist()] for k, kf, relative in self.trail],
        }

    def load_state_dict(self, state: dict, frames: Sequence[Frame]) -> None:
        """Restore a :meth:`state_dict`; the keyframe's image is read again from ``frames`` (the
        sequence, at the keyframe's position)."""
        self.keyframe = state["keyframe"]
        self.keyframe_pose = np.asarray(state["keyframe_pose"], np.float64)
        self.relative = np.asarray(state["relative"], np.float64)
        self.velocity = np.asarray(state.get("velocity", np.eye(4)), np.float64)
        self.lost = int(state["lost"])
        self.lost_run = int(state.get("lost_run", 0))
        self.keyframes = [
            [k, np.asarray(pose, np.float64), parent, np.asarray(relative, np.float64), registered]
            for k, pose, parent, relative, registered in state.get("keyframes", [])
        ]
        self.trail = [
            [k, kf, np.asarray(relative, np.float64)] for k, kf, relative in state.get("trail", [])
        ]
        self.refined = int(state.get("refined", 0))
        self.weighted = int(state.get("weighted", 0))
        self._keyframe_image = None if self.keyframe is None else self._image(frames[self.keyframe])
        # the local model: the last keyframes' points again, at their tracked poses
        self._clouds.clear()
        self._model = self._model_arrays = None
        for k, pose, *_ in self.keyframes[-max(self.model, 1) :]:
            self._add_to_model(frames[k], pose)
