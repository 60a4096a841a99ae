"""Members' ages: which ages a population covers, how its members' ages are drawn, and how
its norms change with age.

A population file's per-sex `age` block (scripts/derive_populations.py) holds the whole
years its records cover, how many records each span of years holds, the mean age of the
records its norms pool (the reference age), and per measurement its change per year of
age: the least-squares line through the records. A member's norm at age a is then

    mean(a) = mean + slope x (a - reference age),   SD unchanged,

a line, not a curve: adult faces and bodies change slowly and the records are too few per
year to tell a curve (ANSUR II Asian women: 71 records over 30 years). The SD stays the
pooled one: it holds the spread of ages too, which over-states a one-age crowd's spread by
slope^2 var(age) / SD^2 (ANSUR II White men's waist: 5.0 mm/year over an SD of 7.7 years
of age, against a 108 mm SD: 13 % of the variance).

Ages are whole years, as the records give them. A member's age is drawn from the records'
own ages within the crowd's age range (uniform inside a span where the source gives spans:
NIOSH's age groups, 3DFN's two-year bins), from the member's own stream (seed, index,
AGE_STREAM): a default crowd has its population's ages, so its norms are the published ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdface.anthropometry.streams import MemberStreams
from crowdface.errors import CrowdfaceError

AGE_STREAM = 0x41474553  # "AGES": far from the measurement and body streams and their re-rolls
# The oldest age any population could cover; only bounds the table of years.
MAX_AGE = 120


@dataclass(frozen=True, eq=False)
class AgeModel:
    """One population and sex's ages."""

    coverage: tuple[int, int]  # whole years, inclusive
    reference_age: float  # years: the mean age of the records the norms pool
    records_per_year: np.ndarray  # (MAX_AGE + 1,) records per whole year (a span's count spread evenly)
    head_slope: dict[str, float]  # measurement id -> mm per year (only where the records measured it)
    method: str
    source: str

    @classmethod
    def from_block(cls, block: dict) -> "AgeModel":
        per_year = np.zeros(MAX_AGE + 1)
        for first, last, count in block["distribution"]:
            per_year[int(first):int(last) + 1] += float(count) / (int(last) - int(first) + 1)
        lo, hi = (int(v) for v in block["coverage"])
        return cls((lo, hi), float(block["reference_age"]), per_year,
                   {k: float(v) for k, v in block["slope_per_year"].items()}, str(block["method"]),
                   str(block["source"]))

    def draw(self, seed: int, indices, ages: tuple[int, int] | None) -> np.ndarray:
        """Whole-year ages (N,) of members `indices`, from the records' ages within `ages`
        (inclusive; None: the whole coverage), one uniform from each member's own stream."""
        lo, hi = self.coverage if ages is None else ages
        weights = self.records_per_year[lo:hi + 1]
        if weights.sum() <= 0:
            raise CrowdfaceError(f"the records hold nobody aged {lo}-{hi} ({self.source})")
        cumulative = np.cumsum(weights) / weights.sum()
        u = MemberStreams(seed, list(indices), AGE_STREAM).uniforms(0, 1)[:, 0]
        return lo + np.minimum(np.searchsorted(cumulative, u, side="right"), len(weights) - 1)


def parse_ages(text: str) -> tuple[int, int]:
    """`--ages 20-40` -> (20, 40): whole years, inclusive; one number is one age."""
    parts = str(text).replace(" ", "").split("-")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (1, 2):
        raise CrowdfaceError(f"--ages must be whole years FROM-TO such as 20-40, got {text!r}")
    return valid_ages((values[0], values[-1]))


def valid_ages(ages) -> tuple[int, int]:
    """An age range as (first, last) whole years, checked on its own (not against populations)."""
    try:
        lo, hi = ages
    except (TypeError, ValueError):
        raise CrowdfaceError(f"the age range must be two whole years (from, to), got {ages!r}") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (lo, hi)):
        raise CrowdfaceError(f"the age range must be whole years, got {lo!r}-{hi!r}")
    if not 0 <= lo <= hi <= MAX_AGE:
        raise CrowdfaceError(f"the age range {lo}-{hi} must run from a younger to an older age, 0-{MAX_AGE} years")
    return int(lo), int(hi)
