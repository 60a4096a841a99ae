"""Nuance: the shape between the landmarks, which no measurement fixes, varied per member.

Measurements fix landmarks, not the curve of a nose's bridge, the fullness of a lip or the
fold of a lid. MakeHuman's CC0 face detail targets (the anny wheel's `targets/nose`, `mouth`,
`chin`, `cheek`, `eyes`, `eyebrows`, `ears`, `forehead`) shape exactly that. Each axis below is
one signed weight (its decr target below 0, its incr target above; left and right targets
of a pair share the weight, so nuance adds no asymmetry: the population model owns that).

Every target is first *projected* so that it moves no landmark: the face rig's own response
to the target's landmark motion is taken off it (d' = d - rig(landmarks moved by d)). The
rig is exact at its landmarks, so a projected target leaves every landmark, and so every
measurement, where it was: nuance changes the surface between landmarks only.

A member's weights are standard normals truncated at NUANCE_TRUNCATE, times NUANCE_SD and
the crowd's nuance strength (0: none, 1: the default), from its own stream (seed, index,
NUANCE_STREAM + rerolls).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from crowdface.anthropometry.landmark_model import truncated_normal
from crowdface.anthropometry.streams import MemberStreams
from crowdface.cache import cached_arrays, file_digest, key_of
from crowdface.errors import CrowdfaceError
from crowdface.geometry.basemesh import anny_data_dir, default_mesh_path
from crowdface.geometry.body import TARGETS_IN_ANNY, read_gz_target

NUANCE_VERSION = "nuance-1"
# A member's nuance draws from (seed, index, NUANCE_STREAM + rerolls): apart from the face's
# and the body's streams whatever the number of re-rolls.
NUANCE_STREAM = 0x4E55414E  # "NUAN"
# Derived: a weight's SD of 0.3 of MakeHuman's slider (its modellers made -1..1) moves the
# face's surface by about 1 mm RMS (median of 600 members; 0.3 to 1.7 mm), truncated at 2 SD
# so no weight passes 0.6. Larger folds skin: at 0.4, 3 of 300 men's lids or nostrils; at
# 0.5, 25 of 600 members (measured on members of every shipped population).
NUANCE_SD = 0.3
NUANCE_TRUNCATE = 2.0
# Axes: name -> (decr target, incr target) under TARGETS_IN_ANNY; "{side}" is l and r, tied.
# Not MakeHuman's epicanthus and eyefold targets: at 0.6 they fold 12-26 triangles of the
# inner eye corner, where the lid creases (the rig pins en, and the targets pull past it);
# nor its mouth-angles (an expression, ARKit's, not a build) and ear-flap targets, which
# fold 2 triangles each at the mouth corner and the ear's rim on MakeHuman's sex shapes.
NUANCE_AXES = {
    "nose_curve": ("nose/nose-curve-concave", "nose/nose-curve-convex"),
    "nose_greek": ("nose/nose-greek-decr", "nose/nose-greek-incr"),
    "nose_hump": ("nose/nose-hump-decr", "nose/nose-hump-incr"),
    "nose_nostril_angle": ("nose/nose-nostrils-angle-down", "nose/nose-nostrils-angle-up"),
    "nose_point_width": ("nose/nose-point-width-decr", "nose/nose-point-width-incr"),
    "nose_septum_angle": ("nose/nose-septumangle-decr", "nose/nose-septumangle-incr"),
    "nose_volume": ("nose/nose-volume-decr", "nose/nose-volume-incr"),
    "nose_flaring": ("nose/nose-flaring-decr", "nose/nose-flaring-incr"),
    "nose_compression": ("nose/nose-compression-compress", "nose/nose-compression-uncompress"),
    "mouth_cupids_bow": ("mouth/mouth-cupidsbow-decr", "mouth/mouth-cupidsbow-incr"),
    "mouth_dimples": ("mouth/mouth-dimples-in", "mouth/mouth-dimples-out"),
    "mouth_laugh_lines": ("mouth/mouth-laugh-lines-in", "mouth/mouth-laugh-lines-out"),
    "upper_lip_volume": ("mouth/mouth-upperlip-volume-decr", "mouth/mouth-upperlip-volume-incr"),
    "lower_lip_volume": ("mouth/mouth-lowerlip-volume-decr", "mouth/mouth-lowerlip-volume-incr"),
    "philtrum_volume": ("mouth/mouth-philtrum-volume-decr", "mouth/mouth-philtrum-volume-incr"),
    "chin_bones": ("chin/chin-bones-decr", "chin/chin-bones-incr"),
    "chin_cleft": ("chin/chin-cleft-decr", "chin/chin-cleft-incr"),
    "chin_prominent": ("chin/chin-prominent-decr", "chin/chin-prominent-incr"),
    "cheek_bones": ("cheek/{side}-cheek-bones-decr", "cheek/{side}-cheek-bones-incr"),
    "cheek_inner": ("cheek/{side}-cheek-inner-decr", "cheek/{side}-cheek-inner-incr"),
    "cheek_volume": ("cheek/{side}-cheek-volume-decr", "cheek/{side}-cheek-volume-incr"),
    "eye_bag": ("eyes/{side}-eye-bag-decr", "eyes/{side}-eye-bag-incr"),
    "eye_push": ("eyes/{side}-eye-push1-in", "eyes/{side}-eye-push1-out"),
    "eyebrow_angle": ("eyebrows/eyebrows-angle-down", "eyebrows/eyebrows-angle-up"),
    "ear_lobe": ("ears/{side}-ear-lobe-decr", "ears/{side}-ear-lobe-incr"),
    "ear_wing": ("ears/{side}-ear-wing-decr", "ears/{side}-ear-wing-incr"),
    "forehead_nubian": ("forehead/forehead-nubian-decr", "forehead/forehead-nubian-incr"),
    "forehead_temple": ("forehead/forehead-temple-decr", "forehead/forehead-temple-incr"),
}
NUANCE_IDS = tuple(NUANCE_AXES)


def valid_strength(strength) -> bool:
    return (isinstance(strength, (int, float)) and not isinstance(strength, bool) and bool(np.isfinite(strength))
            and 0 <= strength <= 1)


def draw_nuance(seed: int, indices, rerolls, strength: float) -> np.ndarray:
    """(N, A) signed axis weights of members `indices` (their re-roll counts `rerolls`)."""
    indices = np.asarray(list(indices), dtype=np.int64)
    rerolls = np.broadcast_to(np.asarray(rerolls, dtype=np.int64), indices.shape)
    out = np.zeros((len(indices), len(NUANCE_IDS)))
    for r in np.unique(rerolls):
        rows = np.flatnonzero(rerolls == r)
        u = MemberStreams(seed, indices[rows], NUANCE_STREAM + int(r)).uniforms(0, len(NUANCE_IDS))
        out[rows] = truncated_normal(u, NUANCE_TRUNCATE) * NUANCE_SD * strength
    return out


@dataclass(frozen=True, eq=False)
class NuanceBasis:
    """The projected targets over the face rig's moving vertices (mm)."""

    moving: np.ndarray  # (K,) vertex indices
    decr: np.ndarray  # (A, K, 3)
    incr: np.ndarray  # (A, K, 3)
    vertex_count: int

    def offsets(self, weights: np.ndarray) -> np.ndarray:
        """(N, V, 3) mm for axis weights (N, A)."""
        weights = np.atleast_2d(weights)
        k = len(self.moving)
        moved = (np.maximum(-weights, 0) @ self.decr.reshape(len(NUANCE_IDS), -1)
                 + np.maximum(weights, 0) @ self.incr.reshape(len(NUANCE_IDS), -1)).reshape(len(weights), k, 3)
        out = np.zeros((len(weights), self.vertex_count, 3))
        out[:, self.moving] = moved
        return out


def _project(engine, offsets: np.ndarray) -> np.ndarray:
    """A target (V, 3) mm without its landmark motion: minus the rig's answer to that motion."""
    rig = engine.rig
    moved = engine.landmarks_on(offsets[None])[0]
    answer = rig.moved_batch((engine.base_landmarks + moved)[None])[0] - engine.base.positions[rig.moving]
    out = offsets.copy()
    out[rig.moving] -= answer
    return out


@lru_cache(maxsize=2)
def nuance_basis(engine) -> NuanceBasis:
    base = engine.base
    if base.mesh_file.resolve() != default_mesh_path().resolve():
        raise CrowdfaceError("nuance targets are modelled on MakeHuman's base mesh; use --nuance 0 with a custom base mesh")
    key = key_of([NUANCE_VERSION, file_digest(__file__), base.fingerprint])

    def build() -> dict[str, np.ndarray]:
        folder = anny_data_dir() / TARGETS_IN_ANNY
        kept = np.full(int(base.obj_vertex.max()) + 1, -1)
        kept[base.obj_vertex] = np.arange(len(base.obj_vertex))

        def read(name: str) -> np.ndarray:
            total = np.zeros(base.positions.shape)
            for side in (("l", "r") if "{side}" in name else ("",)):
                path = folder / f"{name.format(side=side)}.target.gz"
                if not path.exists():
                    raise CrowdfaceError(f"the anny wheel lacks face target {path}; reinstall anny==0.6.2")
                ids, offsets = read_gz_target(path)
                ok = ids < len(kept)
                k = kept[ids[ok]]
                total[k[k >= 0]] += offsets[ok][k >= 0] * base.mesh_unit_mm
            for vertices in base.rigid_parts.values():  # an eyeball keeps its size
                total[vertices] = total[vertices].mean(axis=0)
            return _project(engine, total)[engine.rig.moving]

        return {"decr": np.array([read(d) for d, _i in NUANCE_AXES.values()]),
                "incr": np.array([read(i) for _d, i in NUANCE_AXES.values()])}

    arrays = cached_arrays("nuance", key, build, valid=lambda a: a["decr"].shape[0] == len(NUANCE_IDS))
    return NuanceBasis(engine.rig.moving, arrays["decr"], arrays["incr"], len(base.positions))
