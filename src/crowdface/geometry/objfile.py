"""Wavefront OBJ reading: how a base mesh enters crowdface (positions, UVs, polygons, groups).

Reading: only what a base mesh needs: `v`, `vt`, `f` with `v/vt` or `v` indices, and `g`
groups. Faces keep their original arity (MakeHuman's base mesh is quads) so an
export can hand the artist the same polygons they started from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crowdface.errors import CrowdfaceError


@dataclass
class ObjMesh:
    positions: np.ndarray  # (V, 3) float64, file units
    uvs: np.ndarray  # (T, 2) float64
    faces: list[np.ndarray]  # per face: vertex indices (k,)
    face_uvs: list[np.ndarray]  # per face: uv indices (k,) or empty
    face_groups: np.ndarray  # (F,) int index into group_names
    group_names: list[str] = field(default_factory=list)


def _index(number: int, count_so_far: int, token: str) -> int:
    """A 0-based index from an OBJ index: 1-based, or negative counting back from the last
    element read so far (the OBJ spec's relative indices)."""
    if number == 0:
        raise ValueError(f"index 0 in {token!r}: OBJ indices start at 1")
    return number - 1 if number > 0 else count_so_far + number


def read_obj(path: Path) -> ObjMesh:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise CrowdfaceError(f"cannot read mesh file {path}: {exc.strerror}") from exc
    positions: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[np.ndarray] = []
    face_uvs: list[np.ndarray] = []
    face_groups: list[int] = []
    group_ids: dict[str, int] = {}
    current_group = group_ids.setdefault("default", 0)
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line or line[0] == "#":
            continue
        parts = line.split()
        if not parts:
            continue
        tag = parts[0]
        try:
            if tag == "v":
                positions.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif tag == "vt":
                uvs.append([float(parts[1]), float(parts[2])])
            elif tag == "f":
                vi, ti = [], []
                for token in parts[1:]:
                    fields = token.split("/")
                    vi.append(_index(int(fields[0]), len(positions), token))
                    if len(fields) > 1 and fields[1]:
                        ti.append(_index(int(fields[1]), len(uvs), token))
                if len(vi) < 3:
                    raise ValueError("face with fewer than 3 vertices")
                faces.append(np.asarray(vi, dtype=np.int64))
                face_uvs.append(np.asarray(ti, dtype=np.int64))
                face_groups.append(current_group)
            elif tag == "g":
                name = " ".join(parts[1:]) or "default"
                current_group = group_ids.setdefault(name, len(group_ids))
        except (ValueError, IndexError) as exc:
            raise CrowdfaceError(f"{path}:{lineno}: malformed OBJ line {line[:60]!r} ({exc})") from exc
    if not positions or not faces:
        raise CrowdfaceError(f"{path}: no vertices or faces found; is this an OBJ mesh?")
    pos = np.asarray(positions, dtype=np.float64)
    if not np.isfinite(pos).all():
        row = int(np.where(~np.isfinite(pos).all(axis=1))[0][0])
        raise CrowdfaceError(f"{path}: vertex {row + 1} has a coordinate that is not a finite number")
    n = len(pos)
    for f in faces:
        if f.min() < 0 or f.max() >= n:
            bad = int(f.min()) if f.min() < 0 else int(f.max())
            raise CrowdfaceError(f"{path}: a face refers to vertex {bad + 1}, but the file has {n}")
    names = [None] * len(group_ids)
    for name, gid in group_ids.items():
        names[gid] = name
    return ObjMesh(pos, np.asarray(uvs, dtype=np.float64).reshape(-1, 2), faces, face_uvs,
                   np.asarray(face_groups, dtype=np.int64), names)

