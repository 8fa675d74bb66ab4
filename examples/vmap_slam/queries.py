"""The mapper's queries of a finished (or growing) map: the groups to mesh or render after a
recomposition edit, a group's fields as one function of world points, rendering a view with
every object only inside its own box, and meshing the objects and the background."""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import Tensor

import batchfield as bf
from batchfield.render import render_rays, termination_weights_from_logits

from .bounds import box_tensors
from .data.frames import check_pose
from .fields import FieldGroup, MapState, Recompose, field_frames

__all__ = ["MapQueries"]


class MapQueries(MapState):
    """The query half of :class:`~vmap_slam.mapper.Mapper`: meshing and rendering."""

    def query_groups(self, edit: Recompose | None = None) -> list[FieldGroup]:
        """The groups to mesh or render after ``edit``: the objects not removed (with their
        moved boxes and field-from-world transforms) and the background, when it has points."""
        groups = []
        objects = self._object_query(edit)
        if objects is not None:
            groups.append(objects)
        if len(self.background.bounds):
            groups.append(FieldGroup(self.background_fields, [self.background]))
        return groups

    def _object_query(self, edit: Recompose | None) -> FieldGroup | None:
        """The objects not removed by ``edit``, with their boxes and field-from-world transforms
        after it (``None`` when none is left)."""
        edit = edit or Recompose()
        unknown = (set(edit.move) | edit.remove) - set(self.objects)
        if unknown:
            raise KeyError(f"no such objects in the map: {sorted(unknown)}")
        objs = [o for o in self.objects.values() if o.instance not in edit.remove]
        if not objs:
            return None
        moves = [np.asarray(edit.move.get(o.instance, np.eye(4)), np.float64) for o in objs]
        for o, m in zip(objs, moves):
            check_pose(m, f"object {o.instance}", what="its transform")
        return FieldGroup(
            self.object_fields,
            objs,
            boxes=[o.box.transformed(m) for o, m in zip(objs, moves)],
            field_from_world=[np.linalg.inv(m) for m in moves] if edit.move else None,
        )

    def _field_from_world(self, group: FieldGroup) -> Tensor | None:
        if group.field_from_world is None:
            return None
        return torch.tensor(
            np.stack(group.field_from_world), dtype=torch.float32, device=self.device
        )

    def field_fn(self, group: FieldGroup):
        """``points [K, N, 3] → (occupancy [K, N], rgb [K, N, 3])`` on the CPU for the group's
        fields, for the mesher; query points are mapped into each field's frame first."""
        centre, scale = field_frames(group.members, self.device)
        inv = self._field_from_world(group)

        def fn(points: Tensor) -> tuple[Tensor, Tensor]:
            p = points.to(self.device)
            if inv is not None:
                p = bf.rays.transform_points(inv, p)
            logit, rgb = group.bank(p, ids=group.ids, centre=centre, scale=scale)
            return torch.sigmoid(self.cfg.occupancy_scale * logit.squeeze(-1)).cpu(), rgb.cpu()

        return fn

    @torch.no_grad()
    def render_view(
        self,
        pose: np.ndarray,
        camera,
        spacing: float = 0.02,
        chunk: int = 1024,
        edit: Recompose | None = None,
    ) -> dict[str, np.ndarray]:
        """Render the map from a camera pose: every object only inside its own box, composited
        nearest-first with the background (the paper's scene rendering).

        Args:
            pose: ``[4, 4]`` world-from-camera (OpenCV axes).
            camera: a :class:`batchfield.rays.PinholeCamera`.
            spacing: sample spacing along each ray inside each box (at most 512 per box; a novel
                view has no depth to guide the samples).
            chunk: rays per batched call.
            edit: move or remove objects first (the paper's scene recomposition).

        Returns:
            ``rgb uint8 [H, W, 3]``, ``depth float32 [H, W]`` (0 where nothing is hit) and
            ``instance int32 [H, W]`` (the front object's id, 0 for the background or nothing).
        """
        groups = self.query_groups(edit)
        prepared = []
        for group in groups:
            centre, scale = field_frames(group.members, self.device)
            box_pose, half = box_tensors(group.boxes)
            # boxes hug the observed surfaces; pad them so the occupied side of every surface is
            # sampled too (the background's walls and floor lie on its box's faces)
            box_pose, half = box_pose.to(self.device), (half + self.cfg.surface_eps).to(self.device)
            prepared.append((group, centre, scale, box_pose, half, self._field_from_world(group)))
        dirs = bf.rays.camera_rays(camera).reshape(-1, 3).to(self.device)
        origins, dirs = bf.rays.transform_rays(torch.from_numpy(pose).float().to(self.device), dirs)
        labels = torch.tensor(
            [*(o.instance for g in groups for o in g.members), 0], device=self.device
        )
        out_d, out_c, out_i = [], [], []
        for start in range(0, len(dirs), chunk):
            o, d = origins[start : start + chunk], dirs[start : start + chunk]
            if not prepared:  # an empty map renders nothing
                zeros = torch.zeros(len(o), device=self.device)
                out_d.append(zeros)
                out_c.append(torch.zeros(len(o), 3, device=self.device))
                out_i.append(zeros.long())
                continue
            depth, opacity, colour, hits = [], [], [], []
            for group, centre, scale, box_pose, half, inv in prepared:
                near, far, hit = bf.rays.ray_obb_intersect(o, d, box_pose, half)
                n = int(min(512, max(16, math.ceil(float((far - near).amax()) / spacing))))
                # only the (box, ray) pairs that hit are sampled and evaluated, packed by object:
                # cost and memory follow the samples inside boxes, not objects x rays
                box, ray = torch.nonzero(hit, as_tuple=True)
                t = bf.sampling.stratified_samples(near[box, ray], far[box, ray], n, jitter=False)
                pts = o[ray].unsqueeze(1) + t.unsqueeze(-1) * d[ray].unsqueeze(1)  # [pairs, n, 3]
                if inv is not None:
                    pts = bf.rays.transform_points(inv[box], pts)
                slots = torch.tensor(group.ids, device=self.device)[box]
                logit, rgb = group.bank(
                    pts.reshape(-1, 3),
                    model_ids=slots.repeat_interleave(n),
                    ids=group.ids,
                    centre=centre,
                    scale=scale,
                )
                w = termination_weights_from_logits(logit.reshape(-1, n), self.cfg.occupancy_scale)
                r = render_rays(w, t, rgb.reshape(-1, n, 3))
                K = hit.shape[0]
                d_full = torch.zeros(K, len(o), device=self.device)
                a_full = torch.zeros(K, len(o), device=self.device)
                c_full = torch.zeros(K, len(o), 3, device=self.device)
                d_full[box, ray], a_full[box, ray], c_full[box, ray] = r.depth, r.opacity, r.colour
                depth.append(d_full)
                opacity.append(a_full)
                colour.append(c_full)
                hits.append(hit)
            scene = bf.render.composite_fields(
                torch.cat(depth),
                torch.cat(opacity),
                torch.cat(colour),
                hit=torch.cat(hits),
                mode="hard",
            )
            out_d.append(scene.depth)
            out_c.append(scene.colour)
            out_i.append(labels[scene.front])  # front −1 (nothing) → index −1 → the appended 0
        H, W = camera.height, camera.width
        return {
            "rgb": (torch.cat(out_c).clamp(0, 1) * 255)
            .round()
            .to(torch.uint8)
            .reshape(H, W, 3)
            .cpu()
            .numpy(),
            "depth": torch.cat(out_d).reshape(H, W).cpu().numpy().astype(np.float32),
            "instance": torch.cat(out_i).reshape(H, W).cpu().numpy().astype(np.int32),
        }

    def scene_mesh(self) -> bf.mesh.Mesh:
        """The background (in iMAP mode: the whole scene) model's mesh inside its box."""
        bg = self.background
        if not len(bg.bounds):
            return bf.mesh.Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))
        group = FieldGroup(self.background_fields, [bg])
        pose = torch.tensor(bg.box.matrix(), dtype=torch.float32).unsqueeze(0)
        half = torch.tensor(bg.box.half, dtype=torch.float32).unsqueeze(0)
        (mesh,) = bf.mesh.mesh_fields(
            self.field_fn(group),
            pose,
            half,
            voxel_size=group.config.mesh_voxel,
            max_resolution=group.config.mesh_resolution,
        )
        return mesh

    def _kept_views(self) -> tuple[Tensor, Tensor, Tensor] | None:
        """The depth images, poses and intrinsics of every frame the map keeps (its objects'
        and background's keyframes and the live frame), on the host; None before any frame."""
        store = self.store
        if not store.rows or store.depth is None:
            return None
        rows = torch.tensor(sorted(store.rows.values()), dtype=torch.long)
        return (
            store.depth.index_select(0, rows.to(store.depth.device)).cpu(),
            store.pose.index_select(0, rows.to(store.pose.device)).cpu(),
            store.intrinsics.index_select(0, rows.to(store.intrinsics.device)).cpu(),
        )

    def _background_occupancy(self):
        """``points [K, N, 3] → occupancy [K, N]`` of the background model at every point (None
        before the background has a box)."""
        bg = self.background
        if not len(bg.bounds):
            return None
        fn = self.field_fn(FieldGroup(self.background_fields, [bg]))

        def occupancy(points: Tensor) -> Tensor:
            occ, _ = fn(points.reshape(1, -1, 3))
            return occ.reshape(points.shape[:2])

        return occupancy

    def meshes(self, edit: Recompose | None = None) -> dict[int, bf.mesh.Mesh]:
        """One mesh per object (instance id → mesh), extracted inside its box scaled by
        ``mesh_box_scale`` (5% larger by default) and, with ``mesh_keep_near`` > 0, cut to its
        faces within that range of the object's observed points; with ``mesh_free_space`` > 0,
        without the faces the kept frames' depth images show to be free space;
        with ``edit``, moved objects' meshes are where the edit puts them, removed ones absent."""
        group = self._object_query(edit)
        if group is None:
            return {}
        pose, half = box_tensors(group.boxes)
        half = half * self.cfg.mesh_box_scale
        meshes = bf.mesh.mesh_fields(
            self.field_fn(group),
            pose,
            half,
            voxel_size=group.config.mesh_voxel,
            max_resolution=group.config.mesh_resolution,
            names=[f"object {o.instance}" for o in group.members],
            fill_cavities=self.cfg.mesh_cavities != "keep",
            closed_by=self._background_occupancy()
            if self.cfg.mesh_cavities == "fill-scene"
            else None,
        )
        if self.cfg.mesh_keep_near > 0:
            moves = edit.move if edit is not None else {}
            for j, o in enumerate(group.members):
                if meshes[j].is_empty:
                    continue
                points = o.bounds.points  # observed in world coordinates; an edit moves them too
                if o.instance in moves:
                    points = bf.rays.transform_points(
                        np.asarray(moves[o.instance], np.float64), points
                    )
                meshes[j] = bf.mesh.keep_faces_near(meshes[j], points, self.cfg.mesh_keep_near)
                if meshes[j].is_empty:
                    warnings.warn(
                        f"object {o.instance}: no face of its mesh lies within "
                        f"{self.cfg.mesh_keep_near} m of its observed points (--mesh-keep-near): "
                        "empty mesh",
                        stacklevel=2,
                    )
        if self.cfg.mesh_free_space > 0:
            moved = edit.move if edit is not None else {}  # (a moved object left its evidence)
            views = self._kept_views()
            for j, o in enumerate(group.members):
                if views is not None and not meshes[j].is_empty and o.instance not in moved:
                    meshes[j] = bf.mesh.cut_faces_seen_through(
                        meshes[j], *views, self.cfg.mesh_free_space, window=1
                    )
        return {o.instance: m for o, m in zip(group.members, meshes)}
