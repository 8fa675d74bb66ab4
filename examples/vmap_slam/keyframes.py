"""Keyframes: one shared store of frames, per-object keyframe lists, and batched pixel sampling.

vMAP keeps, per object, a buffer of keyframes (a new one every 25 frames for objects, 50 for the
background; 20 at most, pruned at random but never the latest two) and trains every object on
pixels of its keyframes plus the live frame. vMAP's released code copies the images into every
object's buffer; here each frame is stored **once**, in preallocated tensors on the mapping device,
and kept exactly while some keyframe list (or the live slot) refers to it, so memory is
O(frames kept), independent of the number of objects.

:meth:`KeyframeStore.sample` draws the rays of all objects of a step at once: a table of (object,
frame, 2-D box) built from cached per-frame boxes, one random draw for every pixel of every object,
and one gather from the stacked images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from batchfield.losses import OTHER, THIS, UNKNOWN
from batchfield.rays import pinhole_directions
from batchfield.slots import SlotTable

from .data.frames import Frame

#: pixels drawn in an owner's box per ray placed on its own mask (``KeyframeStore.sample``'s
#: ``on_mask``): an object covering a share f of its box is missed by all of them with
#: probability (1 − f)^8 — 0.43 at f = 0.1, 0.06 at f = 0.3
MASK_CANDIDATES = 8

Box2D = tuple[int, int, int, int]  #: ``(y0, y1, x0, x1)``, end-exclusive


@dataclass
class RayBatch:
    """The rays of ``K`` owners for one training step, drawn by :meth:`KeyframeStore.sample`.

    Attributes:
        origins: ``[K, n, 3]`` world camera centres.
        dirs: ``[K, n, 3]`` world directions with unit z in the camera, so ray parameters are
            z-depths.
        depth: ``[K, n]`` observed depth (≤ ``min_depth`` is invalid).
        rgb: ``[K, n, 3]`` observed colour in [0, 1].
        state: ``[K, n]`` :data:`~batchfield.losses.THIS` where the pixel is the owner's,
            ``UNKNOWN`` where its instance is unknown, ``OTHER`` elsewhere.
        kept: ``bool [K]`` on the host (reading it never syncs): whether the owner had a 2-D box
            in some frame of its window; rows of owners not kept are filled but must not be
            trained on.
        far: the far bound of the batch's rays: the largest depth seen in any frame of any
            window (metres).
        near_depth: ``[K, n]`` the smallest valid depth within the store's ``guard`` pixels of
            each ray's pixel (its own included; ``inf`` where none is valid) — the near side of a
            depth edge next to the pixel. ``None`` when the store keeps no guard (``guard=0``:
            use ``depth``).
    """

    origins: Tensor
    dirs: Tensor
    depth: Tensor
    rgb: Tensor
    state: Tensor
    kept: Tensor
    far: float
    near_depth: Tensor | None = None

    def __len__(self) -> int:
        return len(self.kept)

    def select(self, rows: list[int]) -> RayBatch:
        """The batch of the owners at ``rows`` (in that order)."""
        index = torch.tensor(rows, dtype=torch.long, device=self.depth.device)
        return RayBatch(
            *(t.index_select(0, index) for t in (self.origins, self.dirs, self.depth, self.rgb)),
            self.state.index_select(0, index),
            self.kept[torch.tensor(rows, dtype=torch.long)],
            self.far,
            None if self.near_depth is None else self.near_depth.index_select(0, index),
        )

    def points(self, t: Tensor) -> Tensor:
        """World points ``[K, n, S, 3]`` at ray parameters (z-depths) ``t [K, n, S]``."""
        return self.origins.unsqueeze(2) + t.unsqueeze(-1) * self.dirs.unsqueeze(2)


def frame_boxes(instance: np.ndarray, scale: float = 0.2, min_pixels: int = 10) -> dict[int, Box2D]:
    """Every instance's (> 0) 2-D box enlarged by ``scale`` (20%: 10% on each side), clipped to the
    image, in one pass; instances whose box is at most ``min_pixels`` wide are left out.

    Example:
        >>> inst = np.zeros((40, 40), np.int32)
        >>> inst[10:30, 20:40] = 3
        >>> inst[0, 0] = 4  # one pixel: too small
        >>> frame_boxes(inst)
        {3: (8, 32, 18, 40)}
    """
    H, W = instance.shape
    ys, xs = np.nonzero(instance > 0)
    ids = instance[ys, xs]
    out = {}
    for i in np.unique(ids):
        sel = ids == i
        y0, y1, x0, x1 = ys[sel].min(), ys[sel].max() + 1, xs[sel].min(), xs[sel].max() + 1
        if max(y1 - y0, x1 - x0) <= min_pixels:
            continue
        dy, dx = int((y1 - y0) * scale / 2), int((x1 - x0) * scale / 2)
        out[int(i)] = (
            int(max(0, y0 - dy)),
            int(min(H, y1 + dy)),
            int(max(0, x0 - dx)),
            int(min(W, x1 + dx)),
        )
    return out


def near_depth(depth: Tensor, guard: int, min_depth: float = 0.0) -> Tensor:
    """The smallest valid depth (``> min_depth``) within ``guard`` pixels of each pixel — a
    ``(2·guard + 1)²`` window, the pixel's own depth included; ``inf`` where the window holds no
    valid depth. Next to a depth edge this is the near side's depth: what a ray through the pixel
    may pass within a pixel of.

    Args:
        depth: ``[H, W]`` (or ``[B, H, W]``) z-depths, ``≤ min_depth`` invalid.
        guard: the window's half size in pixels (0: the depth itself, invalid → ``inf``).

    Example:
        >>> d = torch.tensor([[2.0, 2.0, 2.0, 0.0], [2.0, 1.0, 2.0, 2.0], [2.0, 2.0, 2.0, 2.0]])
        >>> near_depth(d, 1)
        tensor([[1., 1., 1., 2.],
                [1., 1., 1., 2.],
                [1., 1., 1., 2.]])
    """
    valid = torch.where(depth > min_depth, depth, torch.full_like(depth, float("inf")))
    if guard == 0:
        return valid
    flat = valid.reshape(-1, 1, *depth.shape[-2:])
    k = 2 * guard + 1
    return (-F.max_pool2d(-flat, k, stride=1, padding=guard)).reshape(depth.shape)


def box_threshold(width: int, min_box_pixels: int | None = None) -> int:
    """The widest 2-D box, in pixels, that is too small to train on in an image ``width`` pixels
    wide: ``min_box_pixels`` if given, else the released vMAP code's 10 px at Replica's 1200 px
    width scaled to ``width`` (at least 1).

    Example:
        >>> box_threshold(1200), box_threshold(320), box_threshold(64), box_threshold(320, 10)
        (10, 3, 1, 10)
    """
    if min_box_pixels is not None:
        return int(min_box_pixels)
    return max(1, round(10 * width / 1200))


class SurfaceCoverage:
    """Which parts of each owner's surface its keyframes have observed, on a voxel grid: for
    keyframes chosen by what a frame adds, not only by its age (``VMapConfig.object_keyframe_new_surface``).

    Each keyframe's points (world, metres) mark their voxels of ``voxel`` metres and the voxels
    next to them (a 3 x 3 x 3 block: a point a voxel away from an observed one, depth noise or a
    slightly different view of the same surface, is not new). :meth:`new_share` is the share of a
    frame's occupied voxels that no keyframe has marked.

    Example:
        >>> cov = SurfaceCoverage(0.02)
        >>> floor = np.stack(np.meshgrid(np.arange(0, 0.2, 0.01), np.arange(0, 0.2, 0.01), [0.0]), -1)
        >>> cov.new_share(1, floor.reshape(-1, 3))
        1.0
        >>> cov.add(1, floor.reshape(-1, 3))
        >>> cov.new_share(1, floor.reshape(-1, 3)), cov.new_share(1, floor.reshape(-1, 3) + [0.5, 0, 0])
        (0.0, 1.0)
    """

    #: the voxel keys' range per axis (±2^20 voxels: ±21 km at 2 cm)
    _SPAN = 1 << 21

    def __init__(self, voxel: float = 0.02) -> None:
        if not voxel > 0:
            raise ValueError(f"coverage voxel must be > 0 metres, got {voxel!r}")
        self.voxel = float(voxel)
        self.covered: dict[int, np.ndarray] = {}  #: owner → sorted unique voxel keys

    def _keys(self, points: np.ndarray) -> np.ndarray:
        ijk = np.floor(np.asarray(points, np.float64).reshape(-1, 3) / self.voxel).astype(np.int64)
        ijk += self._SPAN // 2
        return np.unique((ijk[:, 0] * self._SPAN + ijk[:, 1]) * self._SPAN + ijk[:, 2])

    def new_share(self, owner: int, points: np.ndarray) -> float:
        """The share of the voxels ``points`` ``[P, 3]`` occupy that no keyframe of ``owner``
        marked (1.0 for an owner with none; 0.0 for no points)."""
        keys = self._keys(points)
        if len(keys) == 0:
            return 0.0
        covered = self.covered.get(owner)
        if covered is None or len(covered) == 0:
            return 1.0
        at = np.minimum(np.searchsorted(covered, keys), len(covered) - 1)
        return float((covered[at] != keys).mean())

    def add(self, owner: int, points: np.ndarray) -> None:
        """Mark the voxels of a new keyframe's ``points`` (and their neighbours) as observed."""
        keys = self._keys(points)
        if len(keys) == 0:
            return
        s = self._SPAN
        steps = np.array(
            [(a * s + b) * s + c for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)],
            np.int64,
        )
        grown = (keys[:, None] + steps[None, :]).ravel()
        old = self.covered.get(owner)
        self.covered[owner] = np.unique(grown if old is None else np.concatenate([old, grown]))

    def state_dict(self) -> dict:
        """The voxel size and each owner's marked voxel keys (tensors and plain values)."""
        return {
            "voxel": self.voxel,
            "covered": {str(o): torch.from_numpy(v.copy()) for o, v in self.covered.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`."""
        self.voxel = float(state["voxel"])
        self.covered = {int(o): v.numpy().copy() for o, v in state["covered"].items()}


def prune(keyframes: list[int], size: int, rng: torch.Generator) -> None:
    """Keep at most ``size`` keyframes: drop random ones, never the latest two (in place)."""
    if size < 2:
        raise ValueError(f"keyframe buffer must hold at least 2 frames, got {size}")
    while len(keyframes) > size:
        k = int(torch.randint(0, len(keyframes) - 2, (1,), generator=rng))
        del keyframes[k]


def _pixels_in_box(
    r: Tensor, y0: Tensor, y1: Tensor, x0: Tensor, x1: Tensor
) -> tuple[Tensor, Tensor]:
    """Uniform pixels ``(v, u)`` of the boxes ``[y0, y1) × [x0, x1)`` from uniform numbers
    ``r [..., 2]`` in [0, 1) (the box bounds broadcast against ``r[..., 0]``)."""
    v = torch.minimum(y0 + (r[..., 0] * (y1 - y0)).long(), (y1 - 1).clamp_min(0))
    u = torch.minimum(x0 + (r[..., 1] * (x1 - x0)).long(), (x1 - 1).clamp_min(0))
    return v, u


class KeyframeStore:
    """Frames kept for training, each stored once, and every owner's keyframe list.

    Owners are object ids (> 0) and the background (0). Frames are numbered in arrival order.

    Args:
        buffer: keyframes per owner (paper / released config: 20).
        device: where the images live (and rays are drawn).
        box_scale, min_box_pixels: see :func:`frame_boxes`; ``min_box_pixels=None`` scales the
            released code's 10 px at a 1200-pixel-wide image to each frame's width
            (:func:`box_threshold`).
        guard: with ``guard > 0`` every frame also keeps, per pixel, the smallest valid depth
            within ``guard`` pixels (a ``(2·guard + 1)²`` window, :func:`near_depth`; depth 0 is
            invalid), and :meth:`sample` returns it as :attr:`RayBatch.near_depth`.

    Example:
        >>> from batchfield.rays import PinholeCamera
        >>> cam = PinholeCamera(fx=20.0, fy=20.0, cx=15.5, cy=11.5, width=32, height=24)
        >>> inst = np.zeros((24, 32), np.int32); inst[4:20, 8:24] = 1
        >>> f = Frame(np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.float32), inst,
        ...           np.zeros((24, 32), np.int32), np.eye(4), cam, 0, 0.0)
        >>> store = KeyframeStore(buffer=4)
        >>> k = store.insert(f)
        >>> store.add_keyframe(1, k, every=25), store.add_keyframe(1, k, every=25)
        (True, False)
        >>> rays = store.sample([1], [[k]], 8, torch.Generator().manual_seed(0))
        >>> rays.dirs.shape, rays.state.shape, bool(rays.kept[0]), rays.far
        (torch.Size([1, 8, 3]), torch.Size([1, 8]), True, 1.0)
    """

    def __init__(
        self,
        buffer: int = 20,
        device: str | torch.device = "cpu",
        box_scale: float = 0.2,
        min_box_pixels: int | None = None,
        generator: torch.Generator | None = None,
        guard: int = 0,
    ) -> None:
        if buffer < 2:
            raise ValueError(f"keyframe buffer must hold at least 2 frames, got {buffer}")
        if guard < 0:
            raise ValueError(f"guard must be >= 0 pixels, got {guard}")
        self.buffer, self.device, self.guard = buffer, torch.device(device), guard
        self.box_scale, self.min_box_pixels = box_scale, min_box_pixels
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.keyframes: dict[int, list[int]] = {}
        self.live_frame = -1  #: the number of the frame inserted last
        self.count = 0
        self.frames: dict[int, Frame] = {}  #: frame number → the frame (host copy, for outputs)
        self.rows: dict[int, int] = {}  #: frame number → row in the image tensors
        self.boxes: dict[int, dict[int, Box2D]] = {}  #: frame number → instance → 2-D box
        self.max_depth: dict[int, float] = {}  #: frame number → its largest depth (the far bound)
        self._slots: SlotTable | None = None  #: the image tensors' rows, live or free
        self._shape: tuple[int, int] | None = None
        self.rgb = self.depth = self.instance = self.pose = self.intrinsics = None
        self.near: Tensor | None = None  #: per row: :func:`near_depth` of its depth (guard > 0)

    # ------------------------------------------------------------------ storage
    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, k: int) -> bool:
        return k in self.rows

    @property
    def capacity(self) -> int:
        return 0 if self.depth is None else len(self.depth)

    def _allocate(self, capacity: int, H: int, W: int) -> None:
        dev = self.device

        def grow(old: Tensor | None, *shape: int, dtype: torch.dtype) -> Tensor:
            new = torch.zeros(capacity, *shape, dtype=dtype, device=dev)
            if old is not None:
                new[: len(old)] = old
            return new

        self.rgb = grow(self.rgb, H, W, 3, dtype=torch.uint8)
        self.depth = grow(self.depth, H, W, dtype=torch.float32)
        self.instance = grow(self.instance, H, W, dtype=torch.int32)
        self.pose = grow(self.pose, 4, 4, dtype=torch.float32)
        self.intrinsics = grow(self.intrinsics, 4, dtype=torch.float32)
        if self.guard:
            self.near = grow(self.near, H, W, dtype=torch.float32)

    def insert(self, frame: Frame) -> int:
        """Store ``frame`` as the live frame; returns its number. All frames must share a size."""
        H, W = frame.depth.shape
        if self._shape is None:
            self._shape = (H, W)
        elif self._shape != (H, W):
            raise ValueError(
                f"frame {frame.index}: image size {W}x{H} differs from the sequence's "
                f"{self._shape[1]}x{self._shape[0]}"
            )
        if self._slots is None:
            self._slots = SlotTable(8)
            self._allocate(8, H, W)
        elif self._slots.num_live == self._slots.capacity:
            self._allocate(2 * self.capacity, H, W)
            self._slots.grow(self.capacity)
        (row,) = self._slots.allocate(1)
        k = self.count
        self.count += 1
        cam = frame.camera
        self.rgb[row] = torch.tensor(frame.rgb, device=self.device)
        self.depth[row] = torch.from_numpy(frame.depth.astype(np.float32)).to(self.device)
        if self.near is not None:
            self.near[row] = near_depth(self.depth[row], self.guard)
        self.instance[row] = torch.from_numpy(frame.instance.astype(np.int32)).to(self.device)
        self.pose[row] = torch.from_numpy(frame.pose.astype(np.float32)).to(self.device)
        self.intrinsics[row] = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], device=self.device)
        self.rows[k], self.frames[k] = row, frame
        width = frame.instance.shape[1]
        self.boxes[k] = frame_boxes(
            frame.instance, self.box_scale, box_threshold(width, self.min_box_pixels)
        )
        self.max_depth[k] = float(frame.depth.max(initial=0.0))
        self.live_frame = k
        return k

    def add_keyframe(self, owner: int, k: int, every: int, force: bool = False) -> bool:
        """Make frame ``k`` a keyframe of ``owner`` if it has none yet, its last one is at least
        ``every`` frames old, or ``force`` (unless ``k`` is its last keyframe already); prunes the
        owner's list to the buffer size. Returns whether added."""
        if k not in self.rows:
            raise KeyError(f"frame {k} is not in the store")
        kfs = self.keyframes.setdefault(owner, [])
        if kfs and (kfs[-1] == k or (k - kfs[-1] < every and not force)):
            return False
        kfs.append(k)
        prune(kfs, self.buffer, self.generator)
        return True

    def release(self) -> list[int]:
        """Drop frames no keyframe list and not the live slot refers to; returns their numbers."""
        referenced = {self.live_frame}.union(*self.keyframes.values())
        gone = [k for k in self.rows if k not in referenced]
        for k in gone:
            assert self._slots is not None
            self._slots.release([self.rows.pop(k)])
            del self.frames[k], self.boxes[k], self.max_depth[k]
        return gone

    def window(self, owner: int, size: int, generator: torch.Generator | None = None) -> list[int]:
        """The frames an owner's step draws rays from: the live frame and ``size − 1`` of its
        keyframes (no repeats).

        Without ``generator`` they are its latest ``size − 1`` keyframes (the released code's
        window). With it, the *spread* window: its latest keyframe and ``size − 2`` others drawn
        at random (without replacement, from ``generator``) from the rest of its buffer, so every
        keyframe kept is trained on now and then, not only the most recent ones.

        Example:
            >>> store = KeyframeStore(buffer=8)
            >>> store.keyframes[1], store.live_frame = [0, 3, 5, 9, 12], 14
            >>> store.window(1, 3)
            [9, 12, 14]
            >>> w = store.window(1, 3, torch.Generator().manual_seed(0))
            >>> w[1:], w[0] in (0, 3, 5, 9)
            ([12, 14], True)
        """
        kfs = self.keyframes.get(owner, [])
        if size < 2:
            recent: list[int] = []
        elif generator is None or len(kfs) <= size - 1:
            recent = kfs[-(size - 1) :]
        else:
            older = kfs[:-1]
            picks = torch.randperm(len(older), generator=generator)[: size - 2]
            recent = [older[i] for i in sorted(picks.tolist())] + kfs[-1:]
        return list(dict.fromkeys([*recent, self.live_frame]))

    # ------------------------------------------------------------------ sampling
    def sample(
        self,
        owners: list[int],
        windows: list[list[int]],
        n: int,
        generator: torch.Generator,
        whole_image: bool = False,
        on_mask: float = 0.0,
        candidates: int = MASK_CANDIDATES,
    ) -> RayBatch:
        """``n`` rays for each owner, spread evenly over the frames of its window, uniformly inside
        its enlarged 2-D box there (or the whole image when ``whole_image``).

        Frames in which the owner has no box are skipped; an owner with none in its whole window
        gets ``kept = False`` (its rows are filled but must not be trained on).

        ``on_mask`` (a share in [0, 1]) draws that share of each owner's rays — every
        ``1 / on_mask``-th ray, so they spread over the window's frames like the rest — on the
        owner's own pixels: of ``candidates`` pixels drawn uniformly in the box, the first that
        is the owner's (a ray keeps its uniform pixel when none is). An object filling a small
        part of its box — thin legs, a face seen edge-on — then gets that share of its rays on
        its surface instead of its box's share of it. ``0`` draws exactly what it did without it
        (the same random numbers).

        Returns:
            a :class:`RayBatch` (``[K, n]`` rays); its ``far`` is the largest depth of all the
            windows' frames.
        """
        if len(owners) != len(windows):
            raise ValueError(f"{len(owners)} owners but {len(windows)} windows")
        if not 0 <= on_mask <= 1 or candidates < 1:
            raise ValueError(
                f"on_mask must be a share in [0, 1] and candidates >= 1, got {on_mask}, {candidates}"
            )
        H, W = self._shape
        K, F = len(owners), max((len(w) for w in windows), default=1)
        table = np.zeros((K, F, 5), np.int64)  # row, y0, y1, x0, x1
        used = np.zeros(K, np.int64)
        for i, (owner, frames) in enumerate(zip(owners, windows)):
            for k in frames:
                box = (0, H, 0, W) if whole_image else self.boxes[k].get(owner)
                if box is not None:
                    table[i, used[i]] = (self.rows[k], *box)
                    used[i] += 1
        dev = self.device
        table_t = torch.from_numpy(table).to(dev)
        used_t = torch.from_numpy(used).to(dev)
        # ray j of an owner with m frames goes to frame ⌊j·m/n⌋: counts differ by at most one
        slot = (torch.arange(n, device=dev).unsqueeze(0) * used_t.unsqueeze(1)) // n  # [K, n]
        pick = table_t.gather(1, slot.unsqueeze(-1).expand(K, n, 5))
        row, y0, y1, x0, x1 = pick.unbind(-1)
        v, u = _pixels_in_box(torch.rand(K, n, 2, generator=generator, device=dev), y0, y1, x0, x1)
        target = torch.tensor(owners, device=dev).unsqueeze(1)
        if on_mask > 0 and not whole_image:
            v, u = self._on_mask(row, y0, y1, x0, x1, v, u, target, on_mask, candidates, generator)
        flat = (row * H + v) * W + u
        d_cam = pinhole_directions(self.intrinsics[row], u, v)  # [K, n, 3]
        pose = self.pose[row]  # [K, n, 4, 4]
        dirs = (pose[..., :3, :3] @ d_cam.unsqueeze(-1)).squeeze(-1)
        inst = self.instance.view(-1)[flat].long()
        state = torch.where(
            inst == target,
            THIS,
            torch.where(inst < 0, UNKNOWN, OTHER),  # (UNLABELLED pixels)
        )
        return RayBatch(
            origins=pose[..., :3, 3].contiguous(),
            dirs=dirs,
            depth=self.depth.view(-1)[flat],
            rgb=self.rgb.view(-1, 3)[flat].float() / 255,
            state=state,
            kept=torch.from_numpy(used > 0),  # on the host: reading it never syncs
            far=max((self.max_depth[k] for w in windows for k in w), default=0.0),
            near_depth=None if self.near is None else self.near.view(-1)[flat],
        )

    def _on_mask(
        self, row, y0, y1, x0, x1, v, u, target, share: float, candidates: int, generator
    ) -> tuple[Tensor, Tensor]:
        """:meth:`sample`'s ``on_mask``: the pixels ``(v, u) [K, n]`` with every ``1 / share``-th
        ray moved to the first of ``candidates`` uniform pixels of its box that is the owner's."""
        H, W = self._shape
        K, n = v.shape
        j = torch.arange(n, device=v.device)
        chosen = torch.floor((j + 1) * share) > torch.floor(j * share)  # [n], share·n of them
        r = torch.rand(K, n, candidates, 2, generator=generator, device=v.device)
        vc, uc = _pixels_in_box(r, *(b.unsqueeze(-1) for b in (y0, y1, x0, x1)))
        own = self.instance.view(-1)[(row.unsqueeze(-1) * H + vc) * W + uc].long() == (
            target.unsqueeze(-1)
        )  # [K, n, C]
        first = own.to(torch.uint8).argmax(-1, keepdim=True)  # the first of the owner's; 0 if none
        use = chosen & own.any(-1)
        v = torch.where(use, vc.gather(-1, first).squeeze(-1), v)
        u = torch.where(use, uc.gather(-1, first).squeeze(-1), u)
        return v, u

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Numbers, lists, boxes and the host frames (tensors and plain values only)."""
        return {
            "count": self.count,
            "live": self.live_frame,
            "keyframes": {str(o): list(v) for o, v in self.keyframes.items()},
            "frames": {str(k): _frame_state(f) for k, f in self.frames.items()},
            "rng": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` (the image tensors are rebuilt from the frames)."""
        self.__init__(
            self.buffer,
            self.device,
            self.box_scale,
            self.min_box_pixels,
            self.generator,
            self.guard,
        )
        for k, f in sorted(state["frames"].items(), key=lambda kv: int(kv[0])):
            self.count = int(k)
            self.insert(_frame_from_state(f))
        self.count, self.live_frame = state["count"], state["live"]
        self.keyframes = {int(o): list(v) for o, v in state["keyframes"].items()}
        self.generator.set_state(state["rng"])


def _frame_state(f: Frame) -> dict:
    import dataclasses

    return {
        "rgb": torch.from_numpy(f.rgb.copy()),
        "depth": torch.from_numpy(f.depth.copy()),
        "instance": torch.from_numpy(f.instance.copy()),
        "semantic": torch.from_numpy(f.semantic.copy()),
        "pose": torch.from_numpy(f.pose.copy()),
        "index": f.index,
        "timestamp": f.timestamp,
        "camera": dataclasses.asdict(f.camera),
    }


def _frame_from_state(f: dict) -> Frame:
    from batchfield.rays import PinholeCamera

    return Frame(
        f["rgb"].numpy(),
        f["depth"].numpy(),
        f["instance"].numpy(),
        f["semantic"].numpy(),
        f["pose"].numpy(),
        PinholeCamera(**f["camera"]),
        f["index"],
        f["timestamp"],
    )
