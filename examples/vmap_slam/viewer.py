"""Watch the map grow: a live, recorded or replayed 3-D view of a vMAP run, on Rerun.

Rerun (``rerun-sdk``) is the viewer: its native viewer for a desktop, a web viewer served on a
port for a headless machine reached over SSH, and ``.rrd`` recordings that replay later — all from
the same stream of logged entities. (viser, nerfstudio's viewer, was the alternative: it serves a
web page from the running process, but it has no recording format to replay a run without
re-running it, and no timeline to scrub through frames.)

What a run logs, on the timeline ``frame`` (the sequence's frame index):

* ``world/camera`` — the camera pose (``Transform3D``) and intrinsics (``Pinhole``); under it
  ``image/rgb``, ``image/depth`` and ``image/instance`` (the input frame);
* ``world/trajectory`` — the camera positions so far (one line strip); with ``--tracking
  odometry``, ``world/trajectory_true`` — the sequence's own (true) positions, in green — and,
  at the end, ``world/trajectory_optimised`` — the pose graph's trajectory, in orange;
* ``world/objects/<id>/box`` — each object's oriented box, labelled ``"<id> <class name>"`` (``"<id> class <c>"`` where the sequence names no classes) and a
  state (``frozen``, ``skipped N`` when faulty gradients were skipped), in the object's colour
  (the same colours as the run's rendered id images); ``world/objects/<id>/mesh`` — its mesh,
  re-extracted every ``mesh_every`` frames by a background thread from a snapshot of the
  objects' weights; a removed object's entities are cleared;
* ``world/background/mesh`` — the background's mesh (at the end of the run);
* ``plots/loss`` and ``plots/ms/<phase>`` — the loss and the per-frame timings of ``timings.csv``.

Use from the command line: ``vmap-slam run --viewer`` (the native viewer), ``--viewer.web``
(a web viewer; its address is printed), ``--viewer.save run.rrd`` (a recording, no display
needed); ``vmap-slam view RUN_DIR`` replays a finished run folder. See ``docs/vmap_viewer.md``.
"""

from __future__ import annotations

import copy
import errno
import logging
import os
import queue
import re
import socket
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: the mesh thread's niceness (0 = the training threads'; 19 = the lowest priority)
MESH_NICE = 10
#: what ``--viewer`` says when Rerun is not installed
INSTALL_HINT = "the viewer needs Rerun: pip install -e 'examples[viewer]' (the rerun-sdk package)"


class ViewerError(OSError):
    """The viewer cannot do what was asked, in one line naming the recording file or the port."""


def rerun_module() -> Any:
    """``import rerun``, or an :class:`ImportError` that says in one line what to install."""
    try:
        import rerun
    except ImportError as err:
        raise ImportError(INSTALL_HINT) from err
    return rerun


@dataclass
class ViewerArgs:
    """The live / recorded view of a run (Rerun); nothing is shown unless one of these is set."""

    live: bool = False
    """open Rerun's native viewer (needs a display; `--viewer` is short for this)."""
    web: bool = False
    """serve a web viewer instead (headless, over SSH: open the printed address)."""
    web_port: int = 9090
    """the web viewer's port (with --viewer.web; the data stream uses grpc_port)."""
    grpc_port: int = 9876
    """the port the web viewer reads the stream from (with --viewer.web)."""
    save: Path | None = None
    """record the same stream to this .rrd file (no display needed; `rerun FILE` replays it)."""
    mesh_every: int = 10
    """re-extract the object meshes every this many frames (0: only at the end)."""

    def __post_init__(self) -> None:
        if isinstance(self.mesh_every, bool) or self.mesh_every < 0:
            raise ValueError(f"--viewer.mesh-every must be an integer >= 0, got {self.mesh_every}")
        for name in ("web_port", "grpc_port"):
            port = getattr(self, name)
            if not 0 < port < 65536:
                raise ValueError(f"--viewer.{name.replace('_', '-')} must be a port, got {port}")
        if self.save is not None and self.save.suffix != ".rrd":
            raise ValueError(f"--viewer.save must name an .rrd file, got {self.save}")

    @property
    def enabled(self) -> bool:
        return self.live or self.web or self.save is not None


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation → unit quaternion ``[x, y, z, w]``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(rotation, np.float64)).as_quat()


def blueprint(rr: Any) -> Any:
    """The viewer's layout: the 3-D map large on the left; the input frame and its instance mask,
    and the loss and timings, on the right."""
    rrb = rr.blueprint
    return rrb.Blueprint(
        rrb.Horizontal(
            # the objects, their boxes, the camera and its path; the room's mesh (which hides the
            # objects from outside) and the depth's point cloud can be switched on in the viewer
            rrb.Spatial3DView(
                origin="world",
                contents=["+ $origin/**", "- /world/background/**", "- /world/camera/image/depth"],
                name="map",
            ),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(
                        origin="world/camera/image", contents="$origin/rgb", name="input"
                    ),
                    rrb.Spatial2DView(
                        origin="world/camera/image", contents="$origin/instance", name="instances"
                    ),
                ),
                rrb.TimeSeriesView(origin="plots/loss", name="loss"),
                rrb.TimeSeriesView(origin="plots/ms", name="ms per frame"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def check_save(args: ViewerArgs, overwrite: bool = False) -> None:
    """Refuse to record over an existing file unless ``overwrite`` (``--overwrite``), and over a
    folder always."""
    if args.save is not None and args.save.is_dir():
        raise ViewerError(
            errno.EISDIR, f"--viewer.save {args.save} cannot be written: it is a folder"
        )
    if args.save is not None and args.save.exists() and not overwrite:
        raise FileExistsError(
            f"--viewer.save {args.save} exists: give another file, or --overwrite to replace it"
        )


#: the free space a recording needs to start (a run's recording takes tens of MB)
MIN_FREE_BYTES = 64 << 20


def probe(args: ViewerArgs) -> None:
    """Check, before any mapping, that what the viewer needs is there: the recording file can be
    written (its folder made, a file created in it, space left) and the web viewer's ports are
    free.

    Raises:
        ViewerError: naming the file or the port, and the cause.
    """
    if args.save is not None:
        target = Path(args.save)
        start = f"--viewer.save {target} cannot be written"
        if target.is_dir():
            raise ViewerError(errno.EISDIR, f"{start}: it is a folder")
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
            os.close(fd)
            os.unlink(tmp)
        except OSError as err:
            raise ViewerError(err.errno, f"{start}: {err.strerror or err}") from None
        try:
            st = os.statvfs(target.parent)
            free = st.f_bavail * st.f_frsize
        except (OSError, AttributeError):
            free = None
        if free is not None and free < MIN_FREE_BYTES:
            raise ViewerError(
                errno.ENOSPC,
                f"{start}: {os.strerror(errno.ENOSPC)} ({free >> 20} MB free in {target.parent})",
            )
    if args.web:
        for name, port in (("web-port", args.web_port), ("grpc-port", args.grpc_port)):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
                try:
                    sock.bind(("0.0.0.0", port))
                except OSError as err:
                    raise ViewerError(
                        err.errno,
                        f"--viewer.{name} {port} cannot be used: {err.strerror or err} "
                        f"(another program holds it?); give another with --viewer.{name}",
                    ) from None


def _rerun_error(args: ViewerArgs, err: BaseException) -> ViewerError:
    """One line for a Rerun failure, naming the option, file or port it concerns."""
    text = " ".join(str(err).split())[:300]
    port = re.search(r":(\d{2,5})\b", text)
    if port is not None and args.web:
        number = int(port.group(1))
        name = {args.web_port: "web-port", args.grpc_port: "grpc-port"}.get(number)
        if name is not None:
            return ViewerError(f"--viewer.{name} {number}: Rerun failed: {text}")
    if args.save is not None and str(args.save) in text:
        return ViewerError(f"--viewer.save {args.save}: Rerun failed: {text}")
    return ViewerError(f"viewer: Rerun failed: {text}")


def open_stream(args: ViewerArgs, application: str = "vmap-slam", overwrite: bool = False) -> Any:
    """A Rerun recording stream with the sinks ``args`` ask for (file, native viewer, web); an
    existing ``--viewer.save`` file is replaced only with ``overwrite``.

    Raises:
        ViewerError: Rerun could not open a sink (one line naming the file or the port).
    """
    rr = rerun_module()
    check_save(args, overwrite)
    probe(args)
    try:
        return _open_stream(rr, args, application)
    except (ImportError, ValueError, OSError):
        raise
    except Exception as err:  # Rerun's RuntimeErrors
        raise _rerun_error(args, err) from None


def _open_stream(rr: Any, args: ViewerArgs, application: str) -> Any:
    rec = rr.RecordingStream(application)
    layout = blueprint(rr)
    sinks: list[Any] = []
    if args.save is not None:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(args.save)))
    if args.live:
        rec.spawn(connect=False)  # start the native viewer; the sink below connects to it
        sinks.append(rr.GrpcSink())
    # rerun 0.47 renamed GrpcServerSink to RelayServerSink (the old name warns, then goes)
    server_sink = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink
    server = server_sink(port=args.grpc_port) if args.web else None
    if server is not None:  # (one set of sinks: a file and a web viewer together both receive)
        sinks.append(server)
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=layout)
    if server is not None:
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=server.uri)
        log.info(
            "viewer: open http://localhost:%d/?url=%s (over SSH: forward ports %d and %d)",
            args.web_port,
            server.uri,
            args.web_port,
            args.grpc_port,
        )
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def object_label(instance: int, class_id: int, name: str | None = None) -> str:
    """An object's box label: ``"<id> <class name>"``, or ``"<id> class <class id>"`` when the
    sequence names no classes."""
    return f"{instance} {name}" if name else f"{instance} class {class_id}"


class MapViewer:
    """Streams a :class:`~vmap_slam.mapper.Mapper`'s frames and map to Rerun as it runs.

    Args:
        args: where the stream goes (:class:`ViewerArgs`).
        colours: ``[n, 3] uint8`` colours of object ids (the run's id-image palette).
        overwrite: replace an existing ``args.save`` file.
        class_names: ``{class id: name}`` for the boxes' labels (default: none, ids shown).

    Call :meth:`frame` after every ``mapper.add_frame`` and :meth:`finish` at the end. The meshes
    are extracted by one background thread from a snapshot (a copy of the objects' bank and
    boxes), so a training step never waits for marching cubes; what a step does wait for is the
    snapshot itself, timed in :attr:`snapshot_s` (and the images' logging, :attr:`log_s`).
    """

    def __init__(
        self,
        args: ViewerArgs,
        colours: np.ndarray,
        overwrite: bool = False,
        class_names: dict[int, str] | None = None,
    ) -> None:
        self.rr = rerun_module()
        self.args = args
        self.colours = colours
        self.class_names = dict(class_names or {})
        self.rec = open_stream(args, overwrite=overwrite)
        self.trajectory: list[np.ndarray] = []
        self.true_trajectory: list[np.ndarray] = []  #: tracked runs: the sequence's own poses
        self.shown: set[int] = set()
        self.log_s = 0.0
        self.snapshot_s = 0.0
        self.meshes_logged = 0
        self.last_frame = 0
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._worker = threading.Thread(target=self._mesh_worker, name="viewer-meshes", daemon=True)
        self._worker.start()
        self._error: BaseException | None = None
        #: why the viewer stopped mid-run (it then logs nothing more; the run goes on)
        self.failed: str | None = None

    def _give_up(self, err: BaseException) -> None:
        """A Rerun failure mid-run: say so once, in one line, and log nothing more."""
        if self.failed is None:
            self.failed = str(_rerun_error(self.args, err))
            kept = f"; {self.args.save} holds what was logged before" if self.args.save else ""
            log.warning(
                "viewer stopped after frame %d, the run goes on without it: %s%s",
                self.last_frame,
                self.failed,
                kept,
            )

    # ------------------------------------------------------------------ per frame
    def colour(self, instance: int) -> list[int]:
        return [int(c) for c in self.colours[instance % len(self.colours)]]

    def frame(
        self, frame: Any, mapper: Any, row: dict, true_pose: np.ndarray | None = None
    ) -> None:
        """Log one mapped frame: its images and camera, the boxes, timings, and every
        ``mesh_every`` frames a mesh job; with a tracked pose, ``true_pose`` (the sequence's own)
        extends the true trajectory beside the estimated one. A Rerun failure stops the viewer,
        never the run."""
        if self.failed is not None:
            return
        try:
            self._frame(frame, mapper, row)
            if true_pose is not None:
                self.true_trajectory.append(np.asarray(true_pose[:3, 3], np.float32))
                self.rec.log(
                    "world/trajectory_true",
                    self.rr.LineStrips3D([np.stack(self.true_trajectory)], colors=[[90, 200, 90]]),
                )
        except Exception as err:
            self._give_up(err)

    def _frame(self, frame: Any, mapper: Any, row: dict) -> None:
        rr, rec = self.rr, self.rec
        t0 = time.perf_counter()
        rec.set_time("frame", sequence=int(frame.index))
        self.last_frame = int(frame.index)
        cam = frame.camera
        rec.log(
            "world/camera",
            rr.Transform3D(translation=frame.pose[:3, 3], mat3x3=frame.pose[:3, :3]),
        )
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], np.float32)
        rec.log(
            "world/camera/image",
            rr.Pinhole(
                image_from_camera=K,
                resolution=[cam.width, cam.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.3,
            ),
        )
        rec.log("world/camera/image/rgb", rr.Image(frame.rgb))
        rec.log("world/camera/image/depth", rr.DepthImage(frame.depth, meter=1.0))
        rec.log(
            "world/camera/image/instance",
            rr.SegmentationImage(np.clip(frame.instance, 0, None).astype(np.uint16)),
        )
        self.trajectory.append(np.asarray(frame.pose[:3, 3], np.float32))
        rec.log("world/trajectory", rr.LineStrips3D([np.stack(self.trajectory)]))
        self._log_boxes(mapper)
        rec.log("plots/loss", rr.Scalars(float(row.get("loss", 0.0))))
        for key in ("association_s", "bounds_s", "sampling_s", "training_s", "total_s"):
            if key in row:
                rec.log(f"plots/ms/{key[:-2]}", rr.Scalars(1000.0 * float(row[key])))
        self.log_s += time.perf_counter() - t0
        every = self.args.mesh_every
        if every and mapper.frames_seen % every == 0:
            self.submit_meshes(mapper, int(frame.index))

    def _log_boxes(self, mapper: Any) -> None:
        rr, rec = self.rr, self.rec
        skipped = mapper.skipped_objects()
        present = set()
        for obj in mapper.objects.values():
            if obj.bounds.box is None:
                continue
            box = obj.box
            state = []
            if mapper.objects_bank.is_frozen(obj.slot):
                state.append("frozen")
            if skipped.get(obj.instance):
                state.append(f"skipped {skipped[obj.instance]}")
            label = object_label(obj.instance, obj.class_id, self.class_names.get(obj.class_id)) + (
                f" ({', '.join(state)})" if state else ""
            )
            rec.log(
                f"world/objects/{obj.instance}/box",
                rr.Boxes3D(
                    centers=[box.centre],
                    half_sizes=[box.half],
                    quaternions=[rr.Quaternion(xyzw=quaternion_xyzw(box.rotation))],
                    colors=[self.colour(obj.instance)],
                    labels=[label],
                ),
            )
            present.add(obj.instance)
        for gone in self.shown - present:  # removed objects disappear from the view
            for part in ("box", "mesh"):
                rec.log(f"world/objects/{gone}/{part}", rr.Clear(recursive=False))
        self.shown = present

    # ------------------------------------------------------------------ meshes
    def submit_meshes(self, mapper: Any, frame_index: int) -> None:
        """Queue a mesh job from a snapshot of the objects' fields (skipped while the previous job
        is still running: the view then shows slightly older meshes, training never waits)."""
        if self._jobs.full():
            return
        t0 = time.perf_counter()
        snapshot = copy.copy(mapper)
        snapshot.objects = copy.deepcopy(mapper.objects)
        fields = copy.copy(mapper.object_fields)  # (its bank copied, its settings shared)
        fields.bank = copy.deepcopy(mapper.objects_bank)
        snapshot.object_fields = fields
        self.snapshot_s += time.perf_counter() - t0
        self._jobs.put((frame_index, snapshot))

    def _mesh_worker(self) -> None:
        # below the training threads' priority (Linux: per thread, inherited by the threads torch
        # starts from here): on a busy machine meshing takes the cycles training leaves
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), MESH_NICE)
        except (AttributeError, OSError):  # not Linux, or not allowed: normal priority
            pass
        while True:
            job = self._jobs.get()
            if job is None:
                self._jobs.task_done()
                return
            frame_index, snapshot = job
            try:
                self.log_meshes(snapshot.meshes(), frame_index)
            except BaseException as err:  # reported by finish(), never kills the run
                self._error = err
            finally:
                self._jobs.task_done()

    def log_meshes(
        self, meshes: dict, frame_index: int | None, prefix: str = "world/objects"
    ) -> None:
        """Log object meshes (instance → :class:`batchfield.mesh.Mesh`) at ``frame_index``."""
        rr, rec = self.rr, self.rec
        if frame_index is not None:
            rec.set_time("frame", sequence=frame_index)
        for instance, mesh in meshes.items():
            if mesh.is_empty:
                continue
            rec.log(f"{prefix}/{instance}/mesh", mesh_archetype(rr, mesh, self.colour(instance)))
            self.meshes_logged += 1

    def _stop_worker(self) -> None:
        if self._worker.is_alive():
            self._jobs.join()
            self._jobs.put(None)
            self._worker.join()

    def close(self) -> None:
        """Stop the mesh thread and close the stream (what was logged so far stays recorded);
        never raises."""
        self._stop_worker()
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as err:
            self._give_up(err)

    def finish(
        self, mapper: Any, meshes: dict | None = None, optimised: np.ndarray | None = None
    ) -> None:
        """Wait for the mesh thread, log the final object and background meshes (and
        ``optimised``, the pose graph's ``[N, 4, 4]`` poses of a tracked run, as
        ``world/trajectory_optimised``), close the stream (the .rrd file is complete after this).
        Never raises: it runs after the run's commit, and a Rerun failure is one warning line."""
        self._stop_worker()
        if self._error is not None and self.failed is None:
            log.warning("viewer: a mesh update failed: %s", self._error)
        if self.failed is not None:
            self.close()
            return
        try:
            self._finish(mapper, meshes, optimised)
        except Exception as err:
            self._give_up(err)
            self.close()
            return
        if self.args.save is not None:
            try:
                st = os.statvfs(Path(self.args.save).parent)
                if st.f_bavail * st.f_frsize < (1 << 20):
                    log.warning(
                        "viewer: the recording %s may be incomplete: %s",
                        self.args.save,
                        os.strerror(errno.ENOSPC),
                    )
            except (OSError, AttributeError):
                pass

    def _finish(self, mapper: Any, meshes: dict | None, optimised: np.ndarray | None) -> None:
        self._log_boxes(mapper)
        if optimised is not None and len(optimised):
            self.rec.log("world/trajectory_optimised", optimised_strip(self.rr, optimised))
        self.log_meshes(meshes if meshes is not None else mapper.meshes(), self.last_frame)
        scene = mapper.scene_mesh()
        if not scene.is_empty:
            self.rec.log("world/background/mesh", mesh_archetype(self.rr, scene, [160, 160, 160]))
        self.rec.flush()
        self.rec.disconnect()
        log.info(
            "viewer: %d mesh updates; per frame %.1f ms logging and %.1f ms snapshots on average",
            self.meshes_logged,
            1000 * self.log_s / max(1, mapper.frames_seen),
            1000 * self.snapshot_s / max(1, mapper.frames_seen),
        )


OPTIMISED_COLOUR = [255, 150, 40]  #: the pose graph's trajectory (true: green; online: default)


def optimised_strip(rr: Any, poses: np.ndarray) -> Any:
    """The pose graph's trajectory ``[N, 4, 4]`` as one orange line strip."""
    return rr.LineStrips3D([np.asarray(poses, np.float32)[:, :3, 3]], colors=[OPTIMISED_COLOUR])


def mesh_archetype(rr: Any, mesh: Any, colour: list[int]) -> Any:
    """A Rerun ``Mesh3D`` of a :class:`batchfield.mesh.Mesh` (its vertex colours, else one)."""
    colours = (
        np.clip(np.asarray(mesh.colours) * 255, 0, 255).astype(np.uint8)
        if mesh.colours is not None
        else np.tile(np.asarray(colour, np.uint8), (len(mesh.vertices), 1))
    )
    return rr.Mesh3D(
        vertex_positions=np.asarray(mesh.vertices, np.float32),
        triangle_indices=np.asarray(mesh.faces, np.uint32),
        vertex_colors=colours,
    )


def view_run(run: Path, args: ViewerArgs, overwrite: bool = False) -> dict:
    """Replay a finished run folder: its meshes, boxes, trajectory and renders, in the viewer
    ``args`` asks for (default: the native one). Returns what was logged (entity counts)."""
    import json

    from .run_folder import check_committed

    run = Path(run)
    # the folder first (a wrong path is named whether or not Rerun is installed), then Rerun
    if not run.is_dir():
        raise FileNotFoundError(
            f"{run} " + ("is a file, not a run folder" if run.exists() else "does not exist")
        )
    check_committed(run)
    boxes_path = run / "boxes.json"
    if not boxes_path.is_file():
        raise FileNotFoundError(f"{run}: not a finished vmap-slam run folder (no boxes.json)")
    try:
        box_map = json.loads(boxes_path.read_text())
        if not isinstance(box_map, dict):
            raise ValueError(f"expected an object of boxes, got {type(box_map).__name__}")
    except (OSError, ValueError) as err:
        raise ValueError(f"{boxes_path}: not a vmap-slam boxes file ({err})") from None
    rr = rerun_module()
    if not args.enabled:
        args = ViewerArgs(live=True, mesh_every=args.mesh_every)
    rec = open_stream(args, overwrite=overwrite)
    try:
        counts = _replay(rr, rec, run, box_map, args)
    except (ValueError, OSError):
        raise
    except Exception as err:  # Rerun's RuntimeErrors: one line naming the file or the port
        raise _rerun_error(args, err) from None
    log.info("viewer: %s: %s", run, counts)
    return counts


def _replay(rr: Any, rec: Any, run: Path, box_map: dict, args: ViewerArgs) -> dict:
    import json

    from batchfield.mesh import Mesh

    from .outputs import palette

    colours = palette(1022)
    counts = {"boxes": 0, "meshes": 0, "renders": 0, "poses": 0}
    for instance, b in box_map.items():
        rot = np.asarray(b["rotation"], np.float64)
        rec.log(
            f"world/objects/{instance}/box",
            rr.Boxes3D(
                centers=[b["centre"]],
                half_sizes=[b["half_extents"]],
                quaternions=[rr.Quaternion(xyzw=quaternion_xyzw(rot))],
                colors=[[int(c) for c in colours[int(instance) % len(colours)]]],
                labels=[object_label(int(instance), b.get("class_id", 0), b.get("class_name"))],
            ),
            static=True,
        )
        counts["boxes"] += 1
    for ply in sorted((run / "meshes").glob("*.ply")):
        if ply.stem == "combined":
            continue
        mesh = Mesh.read_ply(ply)
        name = ply.stem.removeprefix("object_")
        path = (
            f"world/objects/{name}/mesh"
            if ply.stem.startswith("object_")
            else f"world/{ply.stem}/mesh"
        )
        colour = (
            [int(c) for c in colours[int(name) % len(colours)]] if name.isdigit() else [160] * 3
        )
        rec.log(path, mesh_archetype(rr, mesh, colour), static=True)
        counts["meshes"] += 1
    poses_path = run / "trajectory.json"
    if poses_path.is_file():
        saved = json.loads(poses_path.read_text())
        poses = np.asarray(saved["poses"], np.float64)
        rec.log("world/trajectory", rr.LineStrips3D([poses[:, :3, 3]]), static=True)
        if saved.get("true_poses"):  # a tracked run: the true trajectory beside the estimate
            true = np.asarray(saved["true_poses"], np.float64)
            rec.log(
                "world/trajectory_true",
                rr.LineStrips3D([true[:, :3, 3]], colors=[[90, 200, 90]]),
                static=True,
            )
        if saved.get("optimised_poses"):  # and the pose graph's, at the end
            optimised = np.asarray(saved["optimised_poses"], np.float64)
            rec.log("world/trajectory_optimised", optimised_strip(rr, optimised), static=True)
        for i, pose in enumerate(poses):
            rec.set_time("frame", sequence=i)
            rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        counts["poses"] = len(poses)
    from PIL import Image

    for k, png in enumerate(sorted((run / "renders").glob("*.png"))):
        rec.log(
            f"renders/{png.stem}", rr.Image(np.asarray(Image.open(png).convert("RGB"))), static=True
        )
        counts["renders"] = k + 1
    rec.flush()
    if args.save is not None or not (args.live or args.web):
        rec.disconnect()
    return counts


__all__ = [
    "INSTALL_HINT",
    "MapViewer",
    "ViewerArgs",
    "ViewerError",
    "check_save",
    "mesh_archetype",
    "open_stream",
    "probe",
    "quaternion_xyzw",
    "rerun_module",
    "view_run",
]
