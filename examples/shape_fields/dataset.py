"""The weight dataset: safetensors shards of flattened weights plus a JSON manifest.

Layout of a ``shape-fields fit`` folder::

    manifest.json                 every shape: id, source and hash, normalisation, shard, row and
                                  the shard's SHA-256, training metrics; the architecture
                                  (parameter names, shapes and their order in a flat row), the
                                  decoder (encoding, base, bands, box, activation, what the output
                                  means; HyperDiffusion's MLP3D keys for that recipe) and the fit
                                  settings
    rank-<r>/shard-00000.safetensors   {"weights": [n, P] float32, "shape_index": [n] int64}
    rank-<r>/manifest.json        that rank's shapes and the settings they were fitted with (what
                                  a restart reads to skip them, in any rank, and to refuse other
                                  settings)
    rank-<r>/state.pt             that rank's bank and in-flight shapes (a checkpoint)

A generative model over weights reads ``weights`` rows directly; :func:`load_dataset` gives them
back with the manifest, and :func:`field_from_row` turns a row into a plain ``nn.Module``.
Shards and manifests are written to a temporary name and renamed, so a crash never leaves half a
file; a shard is written before the manifest that lists it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save

import batchfield as bf

from .shapes import Shape  # (or a meshes.MeshShape: the same attributes)

__all__ = [
    "DatasetWriter",
    "field_from_row",
    "finished_records",
    "load_dataset",
    "merge_manifests",
    "read_row",
]

log = logging.getLogger("shape_fields")


def _write_json(path: Path, obj: Any) -> None:
    bf.io.write_atomic(path, json.dumps(obj, indent=1))


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the manifest ({err})") from None


def architecture(bank: bf.ModelBank) -> list[list]:
    """``[[name, shape], …]`` in the order of a flat weight row."""
    return [[name, list(shape)] for name, shape in bank.parameter_shapes.items()]


def flat_row(bank: bf.ModelBank, slot: int) -> torch.Tensor:
    """Slot ``slot``'s weights as one float32 row, in :func:`architecture` order."""
    return torch.cat(
        [bank.leaves[name][slot].detach().reshape(-1) for name in bank.parameter_shapes]
    ).float()


def finished_records(out: Path) -> dict[int, tuple[Path, dict]]:
    """Every shape written into ``out`` by any rank of any run: ``{index: (rank manifest,
    record)}`` (the first rank folder that lists it)."""
    found: dict[int, tuple[Path, dict]] = {}
    for path in sorted(Path(out).glob("rank-*/manifest.json")):
        for r in read_json(path).get("shapes", []):
            found.setdefault(int(r["index"]), (path, r))
    return found


class DatasetWriter:
    """One rank's shards and manifest (see the module docstring)."""

    def __init__(
        self, rank_dir: Path, rank: int, shard_size: int, bank: bf.ModelBank, settings: dict
    ) -> None:
        self.dir, self.rank, self.shard_size = Path(rank_dir), rank, shard_size
        self.settings = settings
        self.arch = architecture(bank)
        path = self.dir / "manifest.json"
        self.records: list[dict] = read_json(path)["shapes"] if path.exists() else []
        self.shards = sorted(self.dir.glob("shard-*.safetensors"))
        self.rows: list[torch.Tensor] = []
        self.pending: list[dict] = []

    def add(self, shape: Shape, bank: bf.ModelBank, slot: int, metrics: dict) -> None:
        """Queue a finished shape (written by the next :meth:`flush`)."""
        self.rows.append(flat_row(bank, slot))
        self.pending.append(
            {
                "index": shape.index,
                "id": shape.name,
                "source": shape.source,
                "hash": shape.digest,
                "normalisation": shape.normalisation,
                "metrics": metrics,
            }
        )

    def flush(self) -> None:
        """Write the queued shapes as new shards, then the manifest that lists them."""
        while self.rows:
            rows, self.rows = self.rows[: self.shard_size], self.rows[self.shard_size :]
            records, self.pending = self.pending[: len(rows)], self.pending[len(rows) :]
            name = f"shard-{len(self.shards):05d}.safetensors"
            blob = save(
                {
                    "weights": torch.stack(rows).contiguous(),
                    "shape_index": torch.tensor([r["index"] for r in records], dtype=torch.int64),
                },
                metadata={"architecture": json.dumps(self.arch)},
            )
            digest = hashlib.sha256(blob).hexdigest()
            bf.io.write_atomic(self.dir / name, blob)  # (whole or not at all, failures named)
            self.shards.append(self.dir / name)
            for row, r in enumerate(records):
                r["shard"], r["row"], r["shard_sha256"] = f"{self.dir.name}/{name}", row, digest
            self.records.extend(records)
            _write_json(
                self.dir / "manifest.json",
                {"rank": self.rank, "settings": self.settings, "shapes": self.records},
            )


def merge_manifests(out: Path, cfg: Any, shapes: Any, settings: dict) -> Path:
    """Gather every rank folder's manifest into ``out/manifest.json`` (shapes sorted by index,
    each once: a shape listed by two rank folders — runs with other numbers of processes over one
    folder — is kept from the first)."""
    from .recipes import decoder_spec

    out = Path(out)
    records = finished_records(out)
    arch = None
    first = next(iter(sorted(out.glob("rank-*/shard-*.safetensors"))), None)
    if first is not None:
        from safetensors import safe_open

        with safe_open(str(first), "pt") as f:
            arch = json.loads(f.metadata()["architecture"])
    rows = [records[i][1] for i in sorted(records)]
    manifest = {
        "format": "batchfield-shape-fields/1",
        "shapes_in_set": len(shapes),
        "shape_set": settings["shape_set"],
        "shapes": rows,
        "architecture": arch,
        "parameters_per_shape": sum(int(torch.tensor(s).prod()) for _, s in arch) if arch else 0,
        "decoder": decoder_spec(cfg, arch or []),
        "config": dataclasses.asdict(cfg),
        "settings": settings,
    }
    missing = len(shapes) - len(rows)
    if missing:
        log.warning(
            "%s lists %d of %d shapes (%d not fitted yet)",
            out / "manifest.json",
            len(rows),
            len(shapes),
            missing,
        )
    _write_json(out / "manifest.json", manifest)
    return out / "manifest.json"


def read_row(out: Path, index: int, factory) -> torch.nn.Module:
    """Shape ``index``'s fitted field, from whichever rank folder of ``out`` holds it (its shard
    checked against the recorded SHA-256)."""
    found = finished_records(out).get(index)
    if found is None:
        raise ValueError(f"{out}: shape {index} is not in any rank manifest")
    path, r = found
    file = Path(out) / r["shard"]
    if r.get("shard_sha256") is not None and _sha256(file) != r["shard_sha256"]:
        raise ValueError(f"{file} does not match its checksum in {path}: it is damaged")
    from safetensors import safe_open

    try:
        with safe_open(str(file), "pt") as f:
            arch = json.loads(f.metadata()["architecture"])
            weights = f.get_tensor("weights")[int(r["row"])]
    except Exception as err:  # safetensors' errors on damaged files
        raise ValueError(f"{file}: not a readable shard ({err})") from None
    return field_from_row(weights, arch, factory)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_dataset(folder: Path) -> tuple[torch.Tensor, dict]:
    """All weight rows ``[S, P]`` (in manifest order) and the manifest of a fit folder.

    Every shard is checked against the SHA-256 its manifest rows record (shards written before
    the checksums existed are read unchecked).

    Raises:
        ValueError: naming the file (and the row) at fault — a manifest without ``shapes``, a
            shape listed twice, a shard that is missing, damaged or does not match its checksum,
            a row beyond its shard, or rows of another width than the manifest's architecture.
    """
    folder = Path(folder)
    path = folder / "manifest.json"
    manifest = read_json(path)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shapes"), list):
        raise ValueError(f"{path}: not a shape-fields manifest (no list of shapes)")
    cache: dict[str, dict] = {}
    rows, seen = [], set()
    for k, r in enumerate(manifest["shapes"]):
        try:
            index, shard, row = r["index"], r["shard"], int(r["row"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: shape entry {k} lacks its index, shard or row") from None
        if index in seen:
            raise ValueError(f"{path}: shape {index} is listed twice (entry {k})")
        seen.add(index)
        file = folder / shard
        if shard not in cache:
            if not file.is_file():
                raise ValueError(f"{path}: entry {k} names the shard {file}, which does not exist")
            expected = r.get("shard_sha256")
            if expected is not None and _sha256(file) != expected:
                raise ValueError(f"{file} does not match its checksum in {path}: it is damaged")
            try:
                cache[shard] = load_file(str(file))
            except Exception as err:  # safetensors' errors on damaged files
                raise ValueError(f"{file}: not a readable shard ({err})") from None
        weights = cache[shard].get("weights")
        if weights is None or not 0 <= row < len(weights):
            raise ValueError(f"{path}: entry {k} names row {row} of {file}, which has no such row")
        rows.append(weights[row])
    width = manifest.get("parameters_per_shape")
    for k, w in enumerate(rows):
        if width is not None and w.numel() != width:
            raise ValueError(
                f"{path}: entry {k} has {w.numel()} weights, the manifest says {width} per shape"
            )
    return (torch.stack(rows) if rows else torch.empty(0, width or 0)), manifest


def field_from_row(row: torch.Tensor, arch: list, factory) -> torch.nn.Module:
    """A plain module (``factory()``) holding the weights of one flat row."""
    module = factory()
    params = dict(module.named_parameters())
    offset = 0
    with torch.no_grad():
        for name, shape in arch:
            n = int(torch.tensor(shape).prod())
            params[name].copy_(row[offset : offset + n].reshape(shape))
            offset += n
    if offset != row.numel():
        raise ValueError(f"a row of {row.numel()} weights does not fit the architecture ({offset})")
    return module
