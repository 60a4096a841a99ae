"""Body measures per population and sex, drawn with the head they belong to.

Each population file's per-sex `body` block holds the body measures of its own individual
records (ANSUR II: all ten; NIOSH 2003: stature, weight and neck girth) and their
correlations with the head measures of the same records. What a source lacks comes from its
`body_reference` (an ANSUR II group, by the rule in scripts/derive_populations.py) and is
marked derived; a population with neither (an imported table) takes ANSUR II White's, by
DEFAULT_BODY_REFERENCE, marked derived too.

A member's body is drawn *given its head*: in z-scores (each measure minus its norm's mean,
over its SD), body = gain @ head + L e, where gain = R_bh R_hh^-1 and L L' = R_bb - gain R_hb
are the records' correlations and e are standard normals truncated at the crowd's +/- k
SDs, from the member's own stream (seed, index, BODY_STREAM + rerolls). So the crowd's
head-body correlations are the records' (a member with a long face tends to be tall, as
soldiers are), and the body values are mean + SD x z. Where a source has only part of the
body (NIOSH), the rest is drawn from the reference's correlations with that part
(conditionally independent of the head given it), assembled into one correlation matrix.

Values are mm except weight (kg); ids and units are geometry.body.BODY_MEASURES'.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from crowdface.anthropometry.landmark_model import truncated_normal
from crowdface.anthropometry.populations import Population, get_population, nearest_correlation
from crowdface.anthropometry.streams import MemberStreams
from crowdface.errors import CrowdfaceError

# A member's body draws from the stream (seed, index, BODY_STREAM + rerolls): far from the
# face's MEASURE_STREAM + rerolls, so no number of re-rolls makes the two share a stream.
BODY_STREAM = 0x424F4459  # "BODY"
DEFAULT_BODY_REFERENCE = "ansur2-white"
# What a body measure may miss by (the tolerances: stature, breadths and lengths
# 2 mm, circumferences 1 %), and what the body solve weighs a miss in. Weight has no such
# bound: a mesh whose girths and lengths are fixed leaves its volume little room, so weight
# is met where MakeHuman's body allows; its 3 % (2 kg on 68 kg) only keeps it from pulling
# the measures above off their tolerances.
TOLERANCE_MM = 2.0
TOLERANCE_FRACTION = 0.01
WEIGHT_TOLERANCE_FRACTION = 0.03

@dataclass(frozen=True)
class BodyMeasure:
    id: str
    unit: str  # "mm" or "kg"
    kind: str  # "length", "girth" or "mass": how its tolerance is counted
    how: str  # how it is taken on the mesh

    @property
    def name(self) -> str:
        return self.id.replace("_", " ").capitalize()


BODY_MEASURES = (
    BodyMeasure("stature", "mm", "length", "highest skin point above the soles"),
    BodyMeasure("weight", "kg", "mass", "skin volume x 980 kg/m^3 (anny's convention; derived)"),
    BodyMeasure("chest_circumference", "mm", "girth",
                "convex hull of the trunk's section through the nipples (the breast's most forward point)"),
    BodyMeasure("waist_circumference", "mm", "girth", "convex hull of anny's waist loop at the navel"),
    BodyMeasure("hip_circumference", "mm", "girth",
                "convex hull of the section through the buttocks' most backward point"),
    BodyMeasure("biacromial_breadth", "mm", "length", "skin points straight above the shoulder joints"),
    BodyMeasure("crotch_height", "mm", "length", "lowest midline skin point of the trunk above the soles"),
    BodyMeasure("arm_length", "mm", "length", "acromion to the skin nearest the elbow, then the wrist joint"),
    BodyMeasure("neck_circumference", "mm", "girth",
                "convex hull of the neck's section at the height of MakeHuman's neck joint"),
    BodyMeasure("foot_length", "mm", "length", "heel to toe tip along the foot's axis, left foot"),
)
BODY_IDS = tuple(m.id for m in BODY_MEASURES)


def tolerance(values: np.ndarray) -> np.ndarray:
    """(..., B) what each measure may miss by, in its unit: 2 mm for lengths, 1 % for girths,
    3 % for weight."""
    kinds = np.array([m.kind for m in BODY_MEASURES])
    fraction = np.where(kinds == "mass", WEIGHT_TOLERANCE_FRACTION, TOLERANCE_FRACTION)
    return np.where(kinds == "length", TOLERANCE_MM, fraction * np.abs(values))




@dataclass(frozen=True, eq=False)
class BodyNorms:
    """The body measures of one population and sex (B,), and how they follow the head."""

    mean: np.ndarray  # mm (weight kg)
    sd: np.ndarray
    derived: np.ndarray  # bool: the value came from the reference population, not the source
    source: tuple[str, ...]
    head_ids: tuple[str, ...]  # the head measurements the body is drawn given
    gain: np.ndarray  # (B, H): the body's expected z-scores per head z-score
    residual: np.ndarray  # (B, B): lower Cholesky factor of the body's correlation given the head
    correlation_source: str
    # Each measure's change per year of age (B,) and the mean age of the records its mean
    # comes from (B,) (anthropometry.ages); zeros and NaN where the records give no ages.
    age_slope: np.ndarray | None = None
    reference_age: np.ndarray | None = None

    def means_at(self, ages: np.ndarray) -> np.ndarray:
        """(N, B) the means for members aged `ages` (N,) years (NaN: the records' own age)."""
        ages = np.asarray(ages, dtype=float)
        if self.age_slope is None:
            return np.repeat(self.mean[None], len(ages), axis=0)
        years = np.nan_to_num(ages[:, None] - self.reference_age[None])
        return self.mean[None] + self.age_slope[None] * years

    def at_age(self, age: float) -> "BodyNorms":
        """These norms for one member aged `age` years (the SDs and correlations stay)."""
        if self.age_slope is None or not np.isfinite(age):
            return self
        return replace(self, mean=self.means_at(np.array([age]))[0])

    def draw(self, head_z: np.ndarray, uniforms: np.ndarray, truncate_sd: float,
             means: np.ndarray | None = None) -> np.ndarray:
        """Body values (N, B) for head z-scores (N, H) and uniforms (N, B) in [0, 1), about
        `means` (N, B) (the members' ages'; default: the records' own)."""
        # einsum, not @: BLAS sums a batch's rows in an order that depends on the batch's size,
        # and a member must be the same bit for bit drawn alone or with others.
        z = (np.einsum("nh,bh->nb", head_z, self.gain)
             + np.einsum("nk,bk->nb", truncated_normal(uniforms, truncate_sd), self.residual))
        return (self.mean if means is None else means) + self.sd * z

    def as_json(self) -> dict:
        return {"ids": list(BODY_IDS), "unit": [m.unit for m in BODY_MEASURES],
                "mean": [float(v) for v in self.mean], "sd": [float(v) for v in self.sd],
                "derived": [bool(v) for v in self.derived], "source": list(self.source),
                "head_ids": list(self.head_ids), "gain": self.gain.tolist(), "residual": self.residual.tolist(),
                "correlation_source": self.correlation_source,
                **({} if self.age_slope is None else {"age_slope_per_year": self.age_slope.tolist(),
                                                      "reference_age_years": self.reference_age.tolist()})}

    @classmethod
    def from_json(cls, doc: dict) -> "BodyNorms":
        if list(doc["ids"]) != list(BODY_IDS):
            raise CrowdfaceError(f"body norms name measures {doc['ids']}, expected {list(BODY_IDS)}")
        b, h = len(BODY_IDS), len(doc["head_ids"])
        gain = np.asarray(doc["gain"], float).reshape(b, h)
        residual = np.asarray(doc["residual"], float).reshape(b, b)
        ages = {}
        if "age_slope_per_year" in doc:
            ages = {"age_slope": np.asarray(doc["age_slope_per_year"], float).reshape(b),
                    "reference_age": np.asarray(doc["reference_age_years"], float).reshape(b)}
        return cls(np.asarray(doc["mean"], float), np.asarray(doc["sd"], float), np.asarray(doc["derived"], bool),
                   tuple(doc["source"]), tuple(doc["head_ids"]), gain, residual, str(doc["correlation_source"]), **ages)


def _block(pop: Population, sex: str) -> dict | None:
    return pop.sexes.get(sex, {}).get("body")


def _correlation(block: dict) -> tuple[list[str], np.ndarray]:
    corr = block["correlation"]
    return list(corr["measures"]), np.asarray(corr["matrix"], float)


def body_norms(pop: Population, sex: str, mset_ids, pops: dict[str, Population] | None = None) -> BodyNorms:
    """The body norms of one population and sex, completed from its reference where needed."""
    own = _block(pop, sex)
    ref_id = (pop.doc.get("body_reference") or {}).get("population", DEFAULT_BODY_REFERENCE)
    need_ref = own is None or any(bid not in own["stats"] for bid in BODY_IDS)
    ref = None
    if need_ref:
        reference = get_population(ref_id, pops)
        ref = _block(reference, sex)
        if ref is None or any(bid not in ref["stats"] for bid in BODY_IDS):
            raise CrowdfaceError(f"population '{pop.id}' borrows its body measures from '{ref_id}', "
                                 f"which has no complete {sex} body block")
    mean, sd, derived, source, slope, age = [], [], [], [], [], []

    def aged(block: dict, bid: str) -> None:
        # A block without ages (an imported table's) changes nothing with age.
        slope.append(float(block.get("age_slope_per_year", {}).get(bid, 0.0)))
        age.append(float(block.get("reference_age", np.nan)))

    for bid in BODY_IDS:
        if own is not None and bid in own["stats"]:
            s = own["stats"][bid]
            mean.append(s["mean"]), sd.append(s["sd"]), derived.append(False), source.append(s["source"])
            aged(own, bid)
        else:
            s = ref["stats"][bid]
            mean.append(s["mean"]), sd.append(s["sd"]), derived.append(True)
            aged(ref, bid)
            source.append(f"derived: {ref_id} ({sex}) {s['source']}, by "
                          f"{'the population file' if pop.doc.get('body_reference') else 'DEFAULT_BODY_REFERENCE'}'s rule")
    head_ids, R, corr_source = body_correlation(pop, sex, mset_ids, pops)
    nb = len(BODY_IDS)
    R_bb, R_bh, R_hh = R[:nb, :nb], R[:nb, nb:], R[nb:, nb:]
    gain = np.linalg.solve(R_hh, R_bh.T).T if head_ids else np.zeros((nb, 0))
    residual = np.linalg.cholesky(nearest_correlation_like(R_bb - gain @ R_bh.T))
    return BodyNorms(np.array(mean, float), np.array(sd, float), np.array(derived), tuple(source), head_ids,
                     gain, residual, corr_source, np.array(slope), np.array(age))


def body_correlation(pop: Population, sex: str, mset_ids, pops: dict[str, Population] | None = None
                     ) -> tuple[tuple[str, ...], np.ndarray, str]:
    """The head measures the body is drawn given, the correlation matrix over BODY_IDS then
    those (positive definite), and where it came from: the source's records, its reference's
    (borrowed), or the two joined (`_joined`)."""
    own = _block(pop, sex)
    ref_id = (pop.doc.get("body_reference") or {}).get("population", DEFAULT_BODY_REFERENCE)
    complete = own is not None and all(bid in own["stats"] for bid in BODY_IDS)
    ref = None if complete else _block(get_population(ref_id, pops), sex)
    if complete:  # the records hold everything
        names, R = _correlation(own)
        source = own["correlation"]["source"]
    elif own is None:  # all from the reference: the head ids it shares with the measurement set
        names, R = _correlation(ref)
        source = f"derived: {ref['correlation']['source']} (borrowed)"
    else:  # the source's own part with its head; the rest through that part, from the reference
        names, R = _joined(own, ref)
        source = (f"{own['correlation']['source']} for its own body measures and head; "
                  f"{ref['correlation']['source']} for the others given those (derived)")
    index = {n: k for k, n in enumerate(names)}
    # Given only the head measures the population itself measured: a derived norm is a soft
    # target of the face model (3DFN's se-gn, a transfer), whose mean it may miss, and the
    # body would inherit the miss.
    measured = set(pop.sex_block(sex)["stats"]) if sex in pop.sexes else set()
    head_ids = tuple(n for n in names if n not in BODY_IDS and n in set(mset_ids) and n in measured)
    order = [index[bid] for bid in BODY_IDS] + [index[hid] for hid in head_ids]
    return head_ids, nearest_correlation(R[np.ix_(order, order)]), source


def nearest_correlation_like(cov: np.ndarray, floor: float = 1e-6) -> np.ndarray:
    """A conditional covariance made positive definite (eigenvalues floored), for Cholesky."""
    w, v = np.linalg.eigh((cov + cov.T) / 2)
    return (v * np.maximum(w, floor)) @ v.T


def _joined(own: dict, ref: dict) -> tuple[list[str], np.ndarray]:
    """One correlation matrix over all body measures and the source's head measures: the
    source's records where they reach (its body part b1 and its head h), the reference's for
    the rest of the body b2 and its link to b1, and b2's link to the head through b1:
    R(b2, h) = R(b2, b1) R(b1, b1)^-1 R(b1, h), the correlation b2 would have if, given b1,
    it told nothing more of the head."""
    own_names, R_own = _correlation(own)
    ref_names, R_ref = _correlation(ref)
    b1 = [bid for bid in BODY_IDS if bid in own["stats"]]
    b2 = [bid for bid in BODY_IDS if bid not in own["stats"]]
    head = [n for n in own_names if n not in BODY_IDS]
    names = b1 + b2 + head
    oi = {n: k for k, n in enumerate(own_names)}
    ri = {n: k for k, n in enumerate(ref_names)}
    R = np.eye(len(names))
    at = {n: k for k, n in enumerate(names)}

    def put(a, b_, value):
        R[at[a], at[b_]] = R[at[b_], at[a]] = value

    for x in b1 + head:
        for y in b1 + head:
            if x != y:
                put(x, y, R_own[oi[x], oi[y]])
    for x in b2:
        for y in b1 + b2:
            if x != y:
                put(x, y, R_ref[ri[x], ri[y]])
    link = np.array([[R_ref[ri[x], ri[y]] for y in b1] for x in b2])  # R(b2, b1), reference
    inv = np.linalg.inv(np.array([[R_ref[ri[x], ri[y]] for y in b1] for x in b1]))
    R_b1h = np.array([[R_own[oi[x], oi[y]] for y in head] for x in b1])
    R_b2h = link @ inv @ R_b1h
    for a, x in enumerate(b2):
        for c, y in enumerate(head):
            put(x, y, R_b2h[a, c])
    return names, R


def head_z(values: np.ndarray, norm_mean: np.ndarray, norm_sd: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(N, H) z-scores of members' head values (N, M) at `columns` under their own norms
    (means (M,) or, each at its member's age, (N, M))."""
    return (values[:, columns] - norm_mean[..., columns]) / norm_sd[columns]


def draw_bodies(norms: BodyNorms, head_values: np.ndarray, head_mean: np.ndarray, head_sd: np.ndarray,
                measurement_ids, seed: int, indices, rerolls, truncate_sd: float,
                ages: np.ndarray | None = None) -> np.ndarray:
    """Body values (N, B) of members `indices` of one population and sex, given their head
    values (N, M, in `measurement_ids` order), their head norms' means ((M,), or (N, M) at
    their ages) and SDs (M,), and their ages (N,) years (None or NaN: the records' own)."""
    column = {mid: k for k, mid in enumerate(measurement_ids)}
    cols = np.array([column[h] for h in norms.head_ids], dtype=int)
    z = head_z(np.atleast_2d(head_values), head_mean, head_sd, cols) if len(cols) else np.zeros((len(indices), 0))
    rerolls = np.broadcast_to(np.asarray(rerolls, dtype=np.int64), (len(indices),))
    uniforms = np.empty((len(indices), len(BODY_IDS)))
    for r in np.unique(rerolls):  # one stream per member; re-rolled members on their own streams
        rows = np.flatnonzero(rerolls == r)
        uniforms[rows] = MemberStreams(seed, np.asarray(indices)[rows], BODY_STREAM + int(r)).uniforms(0, len(BODY_IDS))
    means = None if ages is None else norms.means_at(ages)
    return norms.draw(z, uniforms, truncate_sd, means)
