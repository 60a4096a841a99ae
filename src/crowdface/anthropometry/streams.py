"""Explicit randomness: every member draws from a stream that is a function of (seed, member
index, stream tag) alone, so member i is the same bit for bit however a crowd is generated
(all at once, in chunks, one by one, in any order, on any number of workers).

Two kinds of stream, by what each consumer needs:

- `member_rng`: a numpy Generator seeded by SeedSequence([seed, index, tag]). The thesis
  sampler and the demographic table draw from these (their draws are few and varied).
- `MemberStreams`: counter-based uniforms for a whole batch of members in one array
  expression, for the landmark model's draws (a member's factors and region asymmetries).
  numpy's bit generators are one object per stream: creating one costs about 26 us (most of
  it SeedSequence), more than all of a member's arithmetic, and each draw from it is a Python
  call. Hand-written here because no maintained numpy-only library draws counter-based
  streams for many keys at once: SplitMix64 (Steele, Lea & Flood 2014, "Fast splittable
  pseudorandom number generators", OOPSLA; the generator Java's SplittableRandom uses and
  that seeds xoshiro), whose output for state s + c * GOLDEN_GAMMA is a pure function of the
  counter c, so the batch computes every member's c-th number at once. A member's key is
  the same mix applied to (seed, index, tag) in turn.
"""

from __future__ import annotations

import numpy as np

MEASURE_STREAM = 1
# SplitMix64's constants (Steele, Lea & Flood 2014; Stafford's "Mix13" finaliser).
GOLDEN_GAMMA = np.uint64(0x9E3779B97F4A7C15)
MIX_MULTIPLIERS = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))
MIX_SHIFTS = (np.uint64(30), np.uint64(27), np.uint64(31))
# A uniform takes the top 53 bits: every double in [0, 1) on the 2^-53 grid.
UNIFORM_BITS = np.uint64(11)
UNIFORM_SCALE = 2.0 ** -53


def member_rng(seed: int, index: int, stream: int = MEASURE_STREAM) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index, stream])))


def mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser (a bijection of uint64 with full avalanche)."""
    s1, s2, s3 = MIX_SHIFTS
    m1, m2 = MIX_MULTIPLIERS
    with np.errstate(over="ignore"):  # uint64 arithmetic wraps by design
        x = (x ^ (x >> s1)) * m1
        x = (x ^ (x >> s2)) * m2
    return x ^ (x >> s3)


class MemberStreams:
    """One counter-based stream per member of a batch (see the module's docstring)."""

    def __init__(self, seed: int, indices, stream: int = MEASURE_STREAM, *, keys: np.ndarray | None = None):
        if keys is None:
            with np.errstate(over="ignore"):
                key = mix64(np.uint64(int(seed) % 2**64) + GOLDEN_GAMMA)
                key = mix64(key ^ (np.asarray(list(indices), dtype=np.uint64) + GOLDEN_GAMMA))
                keys = mix64(key ^ np.uint64(int(stream) % 2**64))
        self.keys = np.atleast_1d(keys)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, rows) -> "MemberStreams":
        return MemberStreams(0, (), keys=self.keys[rows])

    def uniforms(self, block: int, count: int) -> np.ndarray:
        """(N, count) uniforms in [0, 1): numbers block * count .. block * count + count - 1 of
        each member's stream (a consumer numbers its blocks: draw t of a member is block t)."""
        counters = np.arange(block * count + 1, (block + 1) * count + 1, dtype=np.uint64)
        with np.errstate(over="ignore"):
            state = self.keys[:, None] + counters[None, :] * GOLDEN_GAMMA
        return (mix64(state) >> UNIFORM_BITS).astype(np.float64) * UNIFORM_SCALE
