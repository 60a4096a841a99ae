"""From a crowd request to measurements: demographics, then one of two samplers.

Randomness (see anthropometry.streams): member i draws only from its own stream, a function
of (seed, i, tag), so a crowd is the same member by member however it is generated (all at
once, in chunks, one by one). The demographic table draws from SeedSequence([seed, DEMOGRAPHICS]).

Samplers (values in mm):
- `thesis`: the thesis's method exactly (3.1.4.3 and 3.1.4.4): see `ThesisModel`.
- `gaussian` (default): a multivariate normal per population and sex in *landmark space*
  (see anthropometry.landmark_model): a member is a landmark configuration, and its values
  are that configuration's measurements, taken as each norm's source defined them.

With `randomize_faces` off (the thesis's "Randomize facial measures: Off", Fig. E.1) every
member's face is its sampler's mean for its population, sex and age instead of a draw; its
sex, population and age are drawn as ever, so they are those of the randomized crowd.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from crowdface.anthropometry.landmark_model import (ASYMMETRY_LIMIT, LANDMARK_MODEL_VERSION, LandmarkModel,
                                                    LandmarkStructure, asymmetry_range, fit_landmark_model)
from crowdface.anthropometry.streams import MEASURE_STREAM, MemberStreams, member_rng
from crowdface.anthropometry.landmark_model import __file__ as landmark_model_file
from crowdface.anthropometry.measurements import MeasurementSet, load_measurement_set
from crowdface.anthropometry.populations import (Population, complete_norms, correlation_pairs, definitions_of)
from crowdface.cache import bytes_digest, cached_arrays, file_digest, key_of
from crowdface.data import MEASUREMENT_FILE
from crowdface.errors import CrowdfaceError

SAMPLERS = ("gaussian", "thesis")
DEMOGRAPHICS = 0x5EED_D3E0
THESIS_RANGE_P = np.array([2 / 9, 5 / 9, 2 / 9])  # 22.222 % / 55.556 % / 22.222 %


# ---------------------------------------------------------------- demographics

def largest_remainder(total: int, weights: list[float]) -> list[int]:
    w = np.asarray(weights, dtype=float)
    exact = total * w / w.sum()
    counts = np.floor(exact).astype(int)
    short = total - counts.sum()
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[:short]] += 1
    return counts.tolist()


def request_errors(size: int, female_percent: float, mix: dict[str, float], pops: dict[str, Population],
                   max_size: int = 1_000_000, ages: tuple[int, int] | None = None) -> dict[str, str]:
    """What is wrong with a crowd request, per field (size, female, mix, ages); empty when nothing is."""
    errors: dict[str, str] = {}
    if not isinstance(size, int) or size <= 0:
        errors["size"] = f"crowd size must be a positive whole number, got {size}"
    elif size > max_size:
        errors["size"] = f"crowd size {size} is absurd: the limit is {max_size:,}"
    if not 0 <= female_percent <= 100:
        errors["female"] = f"the share of women must be a percentage between 0 and 100, got {female_percent}"
    mix_errors = [] if mix else ["the population mix is empty: give at least one population and its share (%)"]
    for pop_id, pct in mix.items():
        if pop_id not in pops:
            mix_errors.append(f"unknown population '{pop_id}' (known: {', '.join(sorted(pops))})")
        elif not np.isfinite(pct):
            mix_errors.append(f"population '{pop_id}' has no valid share ({pct} %)")
        elif pct < 0:
            mix_errors.append(f"population '{pop_id}' has a negative share ({pct} %)")
    total = sum(mix.values())
    if mix and not mix_errors and abs(total - 100) > 1e-6:
        mix_errors.append(f"the population mix sums to {total:g} %, not 100 %")
    if not mix_errors and "female" not in errors:
        for pop_id, pct in mix.items():
            for sex, share in (("female", female_percent), ("male", 100 - female_percent)):
                if pct > 0 and share > 0 and sex not in pops[pop_id].sexes:
                    mix_errors.append(f"population '{pop_id}' has no {sex} data: set its share to 0 or change the share "
                                      "of women")
    if mix_errors:
        errors["mix"] = mix_errors[0]
    elif ages is not None and "female" not in errors:
        age_errors = [age_error(pops[pop_id], sex, ages) for pop_id, pct in mix.items()
                      for sex, share in (("female", female_percent), ("male", 100 - female_percent))
                      if pct > 0 and share > 0]
        age_errors = [e for e in age_errors if e]
        if age_errors:
            errors["ages"] = age_errors[0]
    return errors


def age_error(pop: Population, sex: str, ages: tuple[int, int]) -> str | None:
    """Why population `pop`'s members of that sex cannot be aged `ages`, or None."""
    model = pop.ages(sex)
    plural = {"female": "women", "male": "men"}[sex]
    if model is None:
        return (f"ages {ages[0]}-{ages[1]}: population '{pop.id}' records no ages, so its {plural} cannot be given "
                "an age range; leave the range out")
    lo, hi = model.coverage
    if ages[0] < lo or ages[1] > hi:
        return (f"ages {ages[0]}-{ages[1]}: population '{pop.id}' covers {plural} aged {lo}-{hi} only "
                f"({model.source}); ask for ages inside that, or leave the range out for its own ages")
    if model.records_per_year[ages[0]:ages[1] + 1].sum() <= 0:
        return f"ages {ages[0]}-{ages[1]}: population '{pop.id}' has no {plural} of those ages in its records"
    return None


def validate_request(size: int, female_percent: float, mix: dict[str, float], pops: dict[str, Population],
                     max_size: int = 1_000_000, ages: tuple[int, int] | None = None) -> None:
    errors = request_errors(size, female_percent, mix, pops, max_size, ages)
    if errors:
        raise CrowdfaceError(next(iter(errors.values())))


def demographics(size: int, female_percent: float, mix: dict[str, float], seed: int) -> list[tuple[str, str]]:
    """(sex, population) per member: exact counts on both margins, reproducibly shuffled.

    Population totals and sex totals are each rounded by largest remainder; the women of
    each population are then the cell expectations rounded by largest remainder to the
    women's total, capped by the population's total, so both margins are exact.
    """
    pop_ids = list(mix)
    pop_totals = largest_remainder(size, [mix[p] for p in pop_ids])
    n_female = largest_remainder(size, [female_percent, 100 - female_percent])[0]
    expected = np.array(pop_totals, dtype=float) * n_female / size
    women = np.floor(expected).astype(int)
    order = np.argsort(-(expected - women), kind="stable")
    # Each pass over the populations adds a woman where there is room; there is room for
    # n_female in total, so this ends within n_female passes (bounded even for odd input).
    for k in range(len(order) * (n_female + 1)):
        if women.sum() >= n_female:
            break
        p = order[k % len(order)]
        if women[p] < pop_totals[p]:
            women[p] += 1
    else:
        raise CrowdfaceError(f"cannot split {size} members into the requested sexes and populations")
    table = []
    for p, total, f in zip(pop_ids, pop_totals, women):
        table += [("female", p)] * int(f) + [("male", p)] * int(total - f)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, DEMOGRAPHICS])))
    perm = rng.permutation(len(table))
    return [table[i] for i in perm]


# ---------------------------------------------------------------- the thesis's sampler

@dataclass
class ThesisModel:
    """The thesis's sampler for one population and sex.

    Measures with data: mean +/- 1 SD, three ranges. Measures without data: the base
    value x [RPDM, RPIM] of its region (average over the region's measures with data;
    all measures with data where a region has none), three ranges. Then the asymmetry
    adjustment: one random range per region inside +/- 5 % (min < 0 < max), a draw per
    pair, its sign choosing the larger side, the other side set from it.
    """

    mset: MeasurementSet
    low: np.ndarray
    high: np.ndarray
    asymmetry: float = 1.0  # strength: 1 is the thesis's +/- 5 %
    # The records' change per year (M,) mm, zero where they measured nothing, and their age:
    # the thesis has no ages; its ranges move with the member's age as the records' means do.
    age_response: np.ndarray | None = None
    reference_age: float = float("nan")

    def set_ages(self, slopes: dict[str, float], reference_age: float) -> None:
        self.age_response = np.array([slopes.get(i, 0.0) for i in self.mset.ids])
        self.reference_age = float(reference_age)

    @classmethod
    def build(cls, pop: Population, sex: str, base_values: dict[str, float], mset: MeasurementSet) -> "ThesisModel":
        measured = pop.measured(sex)
        region_of = {m.id: m.region for m in mset.measurements}
        pim = {i: (n.mean + n.sd) / n.mean for i, n in measured.items()}
        pdm = {i: (n.mean - n.sd) / n.mean for i, n in measured.items()}
        low, high = [], []
        for m in mset.measurements:
            if m.id in measured:
                n = measured[m.id]
                low.append(n.mean - n.sd)
                high.append(n.mean + n.sd)
            else:
                ids = [i for i in measured if region_of[i] == m.region] or list(measured)
                low.append(base_values[m.id] * float(np.mean([pdm[i] for i in ids])))
                high.append(base_values[m.id] * float(np.mean([pim[i] for i in ids])))
        return cls(mset, np.array(low), np.array(high))

    def _at_age(self, values: np.ndarray, age: float) -> np.ndarray:
        """Values at the records' own age moved to a member aged `age` (NaN: unchanged)."""
        if self.age_response is not None and np.isfinite(age) and np.isfinite(self.reference_age):
            return values + self.age_response * (age - self.reference_age)
        return values

    def mean(self, age: float = float("nan")) -> np.ndarray:
        """The thesis's average member at `age`: the middle of every range, which is the norm's
        mean where it has data and the base value elsewhere (a region's mean RPDM and RPIM
        average to 1); each side of a pair at its own middle, with no asymmetry drawn."""
        return self._at_age((self.low + self.high) / 2, age)

    def sample(self, rng: np.random.Generator, age: float = float("nan")) -> np.ndarray:
        # Thesis 3.1.4.3.1: split each range in three, pick one (2/9, 5/9, 2/9), uniform inside.
        band = rng.choice(3, size=len(self.low), p=THESIS_RANGE_P)
        values = self._at_age(self.low + (self.high - self.low) / 3 * (band + rng.random(len(self.low))), age)
        # Thesis 3.1.4.4: per region a percentage-of-asymmetry range [lo, hi], lo < 0 < hi,
        # inside +/- 5 %; per pair a draw from it; its sign picks the larger side, and the
        # other side is set to the larger one reduced by that percentage.
        n = len(self.regions)
        lo, hi = asymmetry_range(rng.random(n), rng.random(n), ASYMMETRY_LIMIT * self.asymmetry)
        a = rng.uniform(lo[self.pair_region], hi[self.pair_region])
        lrows, rrows = self.mset.left_rows, self.mset.right_rows
        left, right = values[lrows], values[rrows]
        values[lrows] = np.where(a >= 0, right * (1 - a), left)
        values[rrows] = np.where(a >= 0, right, left * (1 + a))
        return values

    @cached_property
    def regions(self) -> list[str]:
        return sorted({self.mset.measurements[k].region for k in self.mset.left_rows})

    @cached_property
    def pair_region(self) -> np.ndarray:
        return np.array([self.regions.index(self.mset.measurements[k].region) for k in self.mset.left_rows], dtype=int)


# ---------------------------------------------------------------- the landmark-space sampler

def cached_landmark_model(pop: Population, sex: str, base_values: dict[str, float], mset: MeasurementSet,
                          pops: dict[str, Population], structure: LandmarkStructure,
                          truncate_sd: float) -> tuple[LandmarkModel, dict]:
    """`fit_landmark_model` through the disk cache, keyed by everything the fit depends on;
    returns the model and its fit report (see fit_landmark_model)."""
    norms = complete_norms(pop, sex, base_values, mset, pops)
    definitions = definitions_of(norms, mset)
    variant = mset.with_definitions(definitions)
    # The model's own source is part of the key, so a change to the fit refits every model.
    key = key_of({"version": LANDMARK_MODEL_VERSION, "code": file_digest(Path(landmark_model_file)),
                  "pop": pop.id, "sex": sex,
                  "pops": {p.id: p.version for p in pops.values()},
                  "base_landmarks": bytes_digest(np.round(structure.base, 6).tobytes()),
                  "base": {k: round(v, 6) for k, v in sorted(base_values.items())},
                  "measurements": file_digest(MEASUREMENT_FILE), "truncate_sd": truncate_sd})
    built: list = []

    def build() -> dict[str, np.ndarray]:
        pairs, _source = correlation_pairs(pop, sex, pops)
        model, report = fit_landmark_model(structure, variant, norms, pairs, truncate_sd)
        built.append((model, report))
        return {**{name: getattr(model, name) for name in LandmarkModel.ARRAYS},
                **{f"report_{k}": np.array(np.nan if v is None else v) for k, v in report.items()}}

    arrays = cached_arrays("models", f"landmark-{key}", build)
    if built:
        return built[0]
    model = LandmarkModel(structure, variant, truncate_sd=truncate_sd, **{name: arrays[name] for name in LandmarkModel.ARRAYS})
    report = {k[len("report_"):]: (float(v) if v.ndim == 0 else v) for k, v in arrays.items() if k.startswith("report_")}
    return model, report


# ---------------------------------------------------------------- the crowd

@dataclass
class MemberDraw:
    index: int
    sex: str
    population: str
    values: np.ndarray  # (M,) mm, in measurement-set order
    landmarks: np.ndarray | None = None  # (L, 3) mm: the member itself (gaussian); None: numbers only (thesis)
    age: float = float("nan")  # whole years; NaN: its population records no ages


class CrowdSampler:
    """Samples members of one crowd request; models are built once per population and sex.

    The gaussian sampler needs the base mesh's `structure` (its landmarks, symmetry and eyes).
    Without `randomize_faces` every member's face is its model's mean at its age (see the
    module's docstring); so is every re-roll's."""

    def __init__(self, size: int, female_percent: float, mix: dict[str, float], seed: int,
                 sampler: str, base_values: dict[str, float], pops: dict[str, Population],
                 truncate_sd: float = 3.0, mset: MeasurementSet | None = None,
                 structure: LandmarkStructure | None = None, asymmetry: float = 1.0,
                 ages: tuple[int, int] | None = None, randomize_faces: bool = True):
        if sampler not in SAMPLERS:
            raise CrowdfaceError(f"unknown sampler '{sampler}' (use {' or '.join(SAMPLERS)})")
        if not (np.isfinite(truncate_sd) and truncate_sd > 0):
            raise CrowdfaceError(f"--truncate must be a positive number of SDs, got {truncate_sd}")
        validate_request(size, female_percent, mix, pops, ages=ages)
        self.ages = ages  # the crowd's age range, whole years inclusive; None: each population's own
        self.mset = mset or load_measurement_set()
        missing = [m for m in self.mset.ids if m not in base_values]
        if missing:
            raise CrowdfaceError(f"base values lack {', '.join(missing[:5])}")
        if sampler == "gaussian" and structure is None:
            raise CrowdfaceError("the gaussian sampler needs the base mesh's landmark structure")
        self.seed, self.sampler, self.truncate_sd = int(seed), sampler, float(truncate_sd)
        self.table = demographics(size, female_percent, mix, self.seed)
        self.base_values, self.pops, self.structure = base_values, pops, structure
        self.asymmetry = float(asymmetry)  # 1: the thesis's +/- 5 % per region; 0: none
        self.randomize_faces = bool(randomize_faces)
        self._models: dict[tuple[str, str], object] = {}

    def model(self, pop_id: str, sex: str):
        key = (pop_id, sex)
        if key not in self._models:
            pop = self.pops[pop_id]
            if self.sampler == "thesis":
                self._models[key] = ThesisModel.build(pop, sex, self.base_values, self.mset)
            else:
                self._models[key] = cached_landmark_model(pop, sex, self.base_values, self.mset, self.pops,
                                                          self.structure, self.truncate_sd)[0]
            self._models[key].asymmetry = self.asymmetry
            ages = pop.ages(sex)
            if ages is not None:
                self._models[key].set_ages(ages.head_slope, ages.reference_age)
        return self._models[key]

    def member_ages(self, pop_id: str, sex: str, indices) -> np.ndarray:
        """Whole-year ages (N,) of members `indices` of one population and sex (anthropometry.ages):
        NaN where the population records no ages."""
        ages = self.pops[pop_id].ages(sex)
        if ages is None:
            return np.full(len(indices), np.nan)
        return ages.draw(self.seed, indices, self.ages).astype(float)

    def member(self, index: int, stream: int = MEASURE_STREAM) -> MemberDraw:
        """Member `index`; another `stream` re-rolls it reproducibly (the studio's re-roll; without
        `randomize_faces`, the same mean face again)."""
        return self.members([index], stream)[0]

    def members(self, indices=None, stream: int = MEASURE_STREAM) -> list[MemberDraw]:
        """Members drawn from their own streams; the landmark configurations of one population
        and sex are made in batches (matrix products), redraws included."""
        indices = list(range(len(self.table)) if indices is None else indices)
        out: dict[int, MemberDraw] = {}
        groups: dict[tuple[str, str], list[int]] = {}
        for i in indices:
            sex, pop_id = self.table[i]
            groups.setdefault((pop_id, sex), []).append(i)
        for (pop_id, sex), members in groups.items():
            model = self.model(pop_id, sex)
            ages = self.member_ages(pop_id, sex, members)
            if isinstance(model, ThesisModel):
                for i, age in zip(members, ages):
                    values = model.sample(member_rng(self.seed, i, stream), age) if self.randomize_faces \
                        else model.mean(age)
                    out[i] = MemberDraw(i, sex, pop_id, values, age=age)
                continue
            if self.randomize_faces:
                X, values = model.sample_batch(MemberStreams(self.seed, members, stream), ages)
            else:
                X, values = model.mean_faces(ages)
            for k, i in enumerate(members):
                out[i] = MemberDraw(i, sex, pop_id, values[k], X[k], ages[k])
        return [out[i] for i in indices]
