"""TSDF-Fusion, the classical baseline of the paper's Table 2, with Open3D's voxel block grid.

Scene level: every frame's depth fused into one volume. Object level: each object's masked depth
fused into a volume of its own (as the paper does for its object-level TSDF-Fusion numbers), so
objects are as complete as their observed surfaces, and no more — the holes vMAP fills.

Open3D is an optional dependency (``pip install 'batchfield[baselines]'``, or ``open3d-cpu``); the
functions raise a clear ``ImportError`` without it.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from batchfield.mesh import Mesh

from .data.frames import Frame


def open3d_unavailable(what: str = "TSDF-Fusion") -> str | None:
    """Why Open3D cannot be used here for ``what`` (one line), or ``None`` when it loads.

    Any failure counts, not only a missing package: a wheel whose system library is missing
    (Open3D needs ``libusb-1.0`` on Linux) raises ``ImportError`` or ``OSError`` on import.
    """
    try:
        import open3d  # noqa: F401
    except Exception as err:  # (any failure: the reason is reported, whatever it is)
        return (
            f"{what} needs Open3D: pip install open3d-cpu (or open3d); on Debian/Ubuntu "
            f"it also needs the system library libusb-1.0-0 ({type(err).__name__}: {err})"
        )
    return None


def open3d_module(what: str = "TSDF-Fusion"):
    """``import open3d``, or an :class:`ImportError` whose one line says what ``what`` needs."""
    reason = open3d_unavailable(what)
    if reason is not None:
        raise ImportError(reason)
    import open3d as o3d

    return o3d


class TSDFFusion:
    """Fuse RGB-D frames into TSDF volumes: one for the scene, and one per object.

    Args:
        voxel_size: voxel edge (metres; default 1 cm).
        truncation: TSDF truncation distance (metres; default 4 cm).
        max_depth: depths beyond are ignored.
        objects: also fuse each object's masked depth into its own volume.

    Example (skipped without Open3D)::

        fusion = TSDFFusion()
        for frame in reader:
            fusion.integrate(frame)
        scene, objects = fusion.meshes()
    """

    def __init__(
        self,
        voxel_size: float = 0.01,
        truncation: float = 0.04,
        max_depth: float = 8.0,
        objects: bool = True,
    ) -> None:
        self.o3d = open3d_module()
        if voxel_size <= 0 or truncation <= 0:
            raise ValueError(
                f"voxel_size and truncation must be > 0, got {voxel_size}, {truncation}"
            )
        self.voxel_size, self.truncation, self.max_depth = voxel_size, truncation, max_depth
        self.scene = self._volume(blocks=50_000)
        self.objects: dict[int, object] | None = {} if objects else None
        self.frames = 0

    def _volume(self, blocks: int = 1000):
        o3c = self.o3d.core
        return self.o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel_size,
            block_resolution=8,
            block_count=blocks,
            device=o3c.Device("CPU:0"),
        )

    def _integrate(self, volume, frame: Frame, depth: np.ndarray) -> None:
        o3d, o3c = self.o3d, self.o3d.core
        cam = frame.camera
        K = o3c.Tensor([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], o3c.float64)
        E = o3c.Tensor(np.linalg.inv(frame.pose), o3c.float64)  # world → camera
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32)))
        c = o3d.t.geometry.Image(
            o3c.Tensor(np.ascontiguousarray(frame.rgb, dtype=np.float32) / 255)
        )
        mult = self.truncation / self.voxel_size
        try:
            blocks = volume.compute_unique_block_coordinates(d, K, E, 1.0, self.max_depth, mult)
        except RuntimeError as err:  # a mask too small to touch a block (Open3D subsamples depth)
            if "No block is touched" in str(err):
                return
            raise
        volume.integrate(blocks, d, c, K, K, E, 1.0, self.max_depth, mult)

    def integrate(self, frame: Frame) -> None:
        """Fuse one frame (invalid depth — 0 — carries no information)."""
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0).astype(np.float32)
        self._integrate(self.scene, frame, depth)
        if self.objects is not None:
            for i in np.unique(frame.instance):
                if i <= 0:
                    continue
                mask = frame.instance == i
                if not (mask & (depth > 0)).any():
                    continue
                volume = self.objects.get(int(i))
                if volume is None:
                    volume = self.objects[int(i)] = self._volume()
                self._integrate(volume, frame, np.where(mask, depth, 0).astype(np.float32))
        self.frames += 1

    def _mesh(self, volume) -> Mesh:
        if volume.hashmap().size() == 0:  # nothing was ever fused
            return Mesh()
        m = volume.extract_triangle_mesh(weight_threshold=1.0)
        v = m.vertex.positions.numpy().astype(np.float32)
        f = m.triangle.indices.numpy().astype(np.int64) if "indices" in m.triangle else None
        if f is None or not len(v):
            return Mesh()
        c = m.vertex.colors.numpy().astype(np.float32) if "colors" in m.vertex else None
        return Mesh(v, f, np.clip(c, 0, 1) if c is not None and len(c) == len(v) else None)

    def meshes(self) -> tuple[Mesh, dict[int, Mesh]]:
        """``(scene mesh, {object id: mesh})`` by marching cubes of the fused volumes."""
        objects = {i: self._mesh(v) for i, v in (self.objects or {}).items()}
        return self._mesh(self.scene), objects


def tsdf_fusion(frames: Iterable[Frame], **kwargs) -> tuple[Mesh, dict[int, Mesh]]:
    """Fuse all ``frames`` with :class:`TSDFFusion` (keyword arguments go to it)."""
    fusion = TSDFFusion(**kwargs)
    for frame in frames:
        fusion.integrate(frame)
    return fusion.meshes()
