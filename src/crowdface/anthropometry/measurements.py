"""The measurement set: Farkas landmark pairs, each along an axis or as a 3D distance (mm).

Loaded from data/measurements.json. Measuring is vectorised: landmark positions are an
array (..., L, 3) in the order of `MeasurementSet.landmark_ids`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from crowdface.data import MEASUREMENT_FILE
from crowdface.errors import CrowdfaceError

AXES = {"x": 0, "y": 1, "z": 2}
# How a number relates to its two landmarks: projected on an axis, or the straight line.
DEFINITIONS = (*AXES, "3d")
REGIONS = ("head", "face", "orbits", "nose", "mouth", "ears")


@dataclass(frozen=True)
class Measurement:
    id: str
    name: str
    a: str
    b: str
    axis: str  # x, y, z or 3d: the thesis's definition (Table D.1) unless a population's norm gives its own
    region: str
    thesis_moves: str  # a, b or both
    centre: str | None = None
    pair: str | None = None  # the other side's measurement id
    side: str | None = None  # l or r
    role: str = "measure"  # or "link": ties two landmark conventions (n-se)

    @property
    def landmarks(self) -> tuple[str, str]:
        return (self.a, self.b)

    @property
    def bilateral_id(self) -> str:
        """The id shared by the left and right measurement of a pair (e.g. en-ex)."""
        return self.id[:-2] if self.side else self.id


@dataclass(frozen=True)
class LandmarkInfo:
    id: str
    code: str
    name: str
    region: str
    midline: bool


class MeasurementSet:
    def __init__(self, measurements: list[Measurement], landmarks: list[LandmarkInfo]):
        self.measurements = measurements
        self.by_id = {m.id: m for m in measurements}
        self.ids = [m.id for m in measurements]
        self.landmarks = landmarks
        self.landmark_ids = [lm.id for lm in landmarks]
        self.landmark_index = {lid: k for k, lid in enumerate(self.landmark_ids)}
        self.midline = np.array([lm.midline for lm in landmarks])
        self._a = np.array([self.landmark_index[m.a] for m in measurements])
        self._b = np.array([self.landmark_index[m.b] for m in measurements])
        self._axis = np.array([AXES.get(m.axis, -1) for m in measurements])
        self._axis_rows = np.where(self._axis >= 0)[0]
        self._chord_rows = np.where(self._axis < 0)[0]
        # Rows of each left/right pair: left_rows[k] and right_rows[k] are one measure's two sides.
        self.left_rows = np.array([k for k, m in enumerate(measurements) if m.side == "l"], dtype=int)
        self.right_rows = np.array([self.ids.index(measurements[k].pair) for k in self.left_rows], dtype=int)

    def __len__(self) -> int:
        return len(self.measurements)

    @property
    def definitions(self) -> tuple[str, ...]:
        return tuple(m.axis for m in self.measurements)

    def with_definitions(self, definitions: tuple[str, ...]) -> "MeasurementSet":
        """The same measurements, each taken as `definitions` says (one of DEFINITIONS per
        measurement): how a population's sources measured them. Built once per distinct tuple."""
        definitions = tuple(definitions)
        if definitions == self.definitions:
            return self
        if len(definitions) != len(self) or any(d not in DEFINITIONS for d in definitions):
            raise CrowdfaceError(f"measurement definitions must be {len(self)} of {', '.join(DEFINITIONS)}")
        variants = self.__dict__.setdefault("_variants", {})
        if definitions not in variants:
            variants[definitions] = MeasurementSet([replace(m, axis=d) for m, d in zip(self.measurements, definitions)],
                                                   self.landmarks)
        return variants[definitions]

    def get(self, measurement_id: str) -> Measurement:
        try:
            return self.by_id[measurement_id]
        except KeyError:
            raise CrowdfaceError(f"unknown measurement '{measurement_id}' (see 'crowdface measurements')") from None

    def measure(self, landmarks: np.ndarray) -> np.ndarray:
        """Values (..., M) in mm of every measurement for landmark positions (..., L, 3) in mm.

        An axis measure is coordinate(A) - coordinate(B); the data file orders A and B so
        that this is positive on a face (A is left of, above or in front of B).
        """
        lm = np.asarray(landmarks, dtype=float)
        flat = lm.reshape(*lm.shape[:-2], -1)
        out = np.empty(lm.shape[:-2] + (len(self),))
        axis = self._axis_rows
        out[..., axis] = flat[..., 3 * self._a[axis] + self._axis[axis]] - flat[..., 3 * self._b[axis] + self._axis[axis]]
        chord = self._chord_rows
        d = lm[..., self._a[chord], :] - lm[..., self._b[chord], :]
        out[..., chord] = np.sqrt(np.einsum("...c,...c->...", d, d))
        return out

    def jacobian_rows(self, landmarks: np.ndarray) -> np.ndarray:
        """d(value)/d(landmark coordinates) for one face (L, 3): (M, L*3)."""
        return self.jacobians(np.asarray(landmarks)[None])[0]

    def jacobians(self, landmarks: np.ndarray) -> np.ndarray:
        """d(value)/d(landmark coordinates) for faces (N, L, 3): (N, M, L*3). A chord's row is
        the unit vector from B to A (at A; its negative at B), an axis measure's the axis."""
        lm = np.asarray(landmarks, dtype=float)
        n, M = len(lm), len(self)
        d = lm[:, self._a] - lm[:, self._b]
        u = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        axis = self._axis_rows
        u[:, axis] = np.eye(3)[self._axis[axis]]
        J = np.zeros((n, M, len(self.landmark_ids), 3))
        rows = np.arange(M)
        J[:, rows, self._a] += u  # a row's two ends differ, so no entry is written twice
        J[:, rows, self._b] -= u
        return J.reshape(n, M, -1)

    @property
    def used_landmarks(self) -> set[str]:
        """Landmarks some measurement names (as an end point or a centre)."""
        return {lid for m in self.measurements for lid in (m.a, m.b, m.centre) if lid}

    def as_json(self) -> list[dict]:
        out = []
        for m in self.measurements:
            entry = {"id": m.id, "name": m.name, "landmarks": [m.a, m.b], "axis": m.axis, "region": m.region,
                     "role": m.role}
            if m.centre:
                entry["centre"] = m.centre
            if m.pair:
                entry["pair"] = m.pair
            out.append(entry)
        return out


@lru_cache(maxsize=1)
def load_measurement_set() -> MeasurementSet:
    doc = json.loads(MEASUREMENT_FILE.read_text(encoding="utf-8"))
    landmarks = [LandmarkInfo(d["id"], d["code"], d["name"], d["region"], bool(d["midline"])) for d in doc["landmarks"]]
    known = {lm.id for lm in landmarks}
    measurements = []
    for d in doc["measurements"]:
        a, b = d["landmarks"]
        for lid in (a, b, d.get("centre")):
            if lid is not None and lid not in known:
                raise CrowdfaceError(f"{MEASUREMENT_FILE}: measurement {d['id']} names unknown landmark {lid}")
        if d["region"] not in REGIONS:
            raise CrowdfaceError(f"{MEASUREMENT_FILE}: measurement {d['id']} has unknown region {d['region']}")
        measurements.append(Measurement(d["id"], d["name"], a, b, d["axis"], d["region"], d["thesis_moves"],
                                        d.get("centre"), d.get("pair"), d.get("side"), d.get("role", "measure")))
    return MeasurementSet(measurements, landmarks)
