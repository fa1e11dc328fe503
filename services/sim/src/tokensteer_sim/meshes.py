"""Convert the Panda's Collada visual meshes to OBJ once, into a cache directory.

MuJoCo cannot read DAE. Each link's DAE holds several coloured parts; we bake their transforms
and merge the parts of one colour into one OBJ, so a link becomes a few coloured mesh geoms. The
cache lives in `$TOKENSTEER_CACHE` (default `~/.cache/tokensteer`) and is never committed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from tokensteer_proto.cache import cache_dir
from tokensteer_proto.robot import PandaDescription

CACHE_VERSION = 3
CLUSTER_M = 0.008
"""Vertex-clustering cell (m): the DAEs hold ~127k triangles, too many for CPU rendering; ~8 mm keeps the look at 224 px."""


@dataclass(frozen=True)
class VisualPart:
    """One coloured part of a link's visual mesh."""

    path: Path
    rgba: tuple[float, float, float, float]


def visual_parts(desc: PandaDescription, link: str, root: Path | None = None) -> list[VisualPart]:
    """The coloured OBJ parts of `link` (e.g. "link3"), converting its DAE on first use."""
    out = (root or cache_dir()) / f"panda_visual_v{CACHE_VERSION}" / link
    manifest = out / "parts.json"
    if not manifest.is_file():
        _convert(desc.mesh(link, "visual"), out)
    parts = json.loads(manifest.read_text())
    return [VisualPart(out / p["file"], tuple(p["rgba"])) for p in parts]


def _convert(dae: Path, out: Path) -> None:
    import numpy as np
    import trimesh

    scene = trimesh.load(dae, force="scene")
    by_colour: dict[tuple[int, ...], list] = {}
    for mesh in scene.dump():
        colour = getattr(mesh.visual.material, "main_color", None) if hasattr(mesh.visual, "material") else None
        key = tuple(int(c) for c in (colour if colour is not None else (200, 200, 200, 255)))
        by_colour.setdefault(key, []).append(mesh)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    parts = []
    for i, (colour, meshes) in enumerate(sorted(by_colour.items())):
        merged = _cluster(trimesh.util.concatenate(meshes), CLUSTER_M)
        if len(merged.faces) == 0:
            continue
        name = f"part{i}.obj"
        (tmp / name).write_text(trimesh.exchange.obj.export_obj(merged, include_texture=False, include_color=False))
        parts.append({"file": name, "rgba": [float(c) / 255.0 for c in np.asarray(colour)[:4]]})
    (tmp / "parts.json").write_text(json.dumps(parts))
    try:
        tmp.rename(out)  # atomic: a concurrent converter either wins or finds the finished dir
    except OSError:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def _cluster(mesh, cell: float):
    """Decimate by vertex clustering: snap vertices to a `cell` grid, merge, drop degenerate faces."""
    import numpy as np
    import trimesh

    keys = np.round(mesh.vertices / cell).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(first), 3))
    np.add.at(sums, inverse, mesh.vertices)
    counts = np.bincount(inverse, minlength=len(first))[:, None]
    faces = inverse[mesh.faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = np.unique(np.sort(faces[keep], axis=1), axis=0, return_index=True)[1]
    faces = inverse[mesh.faces][keep][np.sort(faces)]
    return trimesh.Trimesh(vertices=sums / counts, faces=faces, process=False)
