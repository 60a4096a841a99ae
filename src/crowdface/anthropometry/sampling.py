"""From a crowd request to measurements: demographics, then one of two samplers.

Randomness: member i draws only from the stream SeedSequence([seed, i, tag]), so a crowd is
the same member by member however it is generated (all at once, in chunks, one by one).
The demographic table draws from SeedSequence([seed, DEMOGRAPHICS]).

Samplers (values in mm):
- `thesis`: the thesis's method exactly (3.1.4.3 and 3.1.4.4): see `ThesisModel`.
- `gaussian` (default): a multivariate normal per population and sex, conditioned on the
  measurement set's additive identities, truncated at +/- k SD: see `GaussianModel`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

from crowdface.anthropometry.measurements import AXES, MeasurementSet, load_measurement_set
from crowdface.cache import cached_arrays, file_digest, key_of
from crowdface.data import MEASUREMENT_FILE
from crowdface.errors import CrowdfaceError
from crowdface.anthropometry.populations import (Norm, Population, complete_norms, correlation_pairs, general_size_correlation,
                                   nearest_correlation)

SAMPLERS = ("gaussian", "thesis")
MODEL_VERSION = "gaussian-1"  # bump when GaussianModel.build changes what it computes
DEMOGRAPHICS = 0x5EED_D3E0
MEASURE_STREAM = 1
ASYMMETRY_LIMIT = 0.05  # thesis 3.1.4.4: the percentage-of-asymmetry range stays inside +/- 5 %
THESIS_RANGE_P = np.array([2 / 9, 5 / 9, 2 / 9])  # 22.222 % / 55.556 % / 22.222 %
# E[a^2] of the asymmetry draw: PAR = [lo, hi], lo ~ U(-L, 0), hi ~ U(0, L), a ~ U(lo, hi):
# E[a^2] = E[(lo^2 + lo hi + hi^2) / 3] = (L^2/3 + 0 + L^2/3) / 3 = 2 L^2 / 9.
ASYMMETRY_SECOND_MOMENT = 2 * ASYMMETRY_LIMIT**2 / 9
# How much a norm counts when identities force a compromise between norms that disagree.
TRUST = {"data": 1.0, "convention": 0.8, "transfer": 0.3, "rule": 0.1}
# A "link" measure (n-se) only ties two landmark conventions together; it holds firm, so the
# sellion-based and nasion-based measures move together instead of pulling n and se apart.
LINK_TRUST = 10.0


def member_rng(seed: int, index: int, stream: int = MEASURE_STREAM) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index, stream])))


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
                   max_size: int = 1_000_000) -> dict[str, str]:
    """What is wrong with a crowd request, per field (size, female, mix); empty when nothing is."""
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
    return errors


def validate_request(size: int, female_percent: float, mix: dict[str, float], pops: dict[str, Population],
                     max_size: int = 1_000_000) -> None:
    errors = request_errors(size, female_percent, mix, pops, max_size)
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

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        # Thesis 3.1.4.3.1: split each range in three, pick one (2/9, 5/9, 2/9), uniform inside.
        band = rng.choice(3, size=len(self.low), p=THESIS_RANGE_P)
        values = self.low + (self.high - self.low) / 3 * (band + rng.random(len(self.low)))
        # Thesis 3.1.4.4: per region a percentage-of-asymmetry range [lo, hi], lo < 0 < hi,
        # inside +/- 5 %; per pair a draw from it; its sign picks the larger side, and the
        # other side is set to the larger one reduced by that percentage.
        lo = -ASYMMETRY_LIMIT * rng.random(len(self.regions))
        hi = ASYMMETRY_LIMIT * rng.random(len(self.regions))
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


# ---------------------------------------------------------------- the gaussian sampler

def chain_structure(mset: MeasurementSet, variable_of: np.ndarray,
                    n_vars: int) -> tuple[np.ndarray, list[int], list[int], list[int]]:
    """Express every axis measure through a spanning tree of the landmark graph.

    An axis measure is coordinate(A) - coordinate(B), so the measures along one axis are the
    edges of a graph on landmarks, and each cycle is an identity (v-gn = v-n + n-gn along Y).
    Returns H (n_vars, n_latent) and the latent variables: the variables off any cycle, and
    for each graph component with cycles the edges of a breadth-first spanning tree. Every
    variable is H @ latent, so the identities hold exactly. Left and right measures share a
    variable, so landmarks are taken without their side (a bilateral width joins two points).
    Also returns the variables of components with cycles, and their latent columns.
    """
    def node(m, lid: str) -> str:
        return lid.rsplit("_", 1)[0] if m.side else lid

    in_cycle: set[int] = set()
    tree_of: dict[int, list[tuple[int, float]]] = {}
    for axis in AXES:
        edges: dict[int, tuple[str, str]] = {}
        for k, m in enumerate(mset.measurements):
            if m.axis == axis:
                edges[int(variable_of[k])] = (node(m, m.a), node(m, m.b))
        if not edges:
            continue
        names = list(dict.fromkeys(n for pair in edges.values() for n in pair))
        at = {name: j for j, name in enumerate(names)}
        edge_var: dict[tuple[int, int], tuple[int, float]] = {}
        for var, (a, b) in edges.items():
            edge_var.setdefault((at[a], at[b]), (var, 1.0))  # coord(a) - coord(b) = +var
            edge_var.setdefault((at[b], at[a]), (var, -1.0))
        rows, cols = zip(*edge_var)
        graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names)))
        n_components, label = connected_components(graph, directed=False)
        for c in range(n_components):
            members = np.where(label == c)[0]
            component_edges = {var for var, (a, b) in edges.items() if label[at[a]] == c}
            if len(component_edges) == len(members) - 1:
                continue  # a tree: no cycle, its variables stay free
            order, predecessor = breadth_first_order(graph, int(members[0]), directed=False)
            # path[n] = coordinate(root) - coordinate(n), as a sum of tree edges.
            path: dict[int, dict[int, float]] = {int(order[0]): {}}
            for w in order[1:]:
                u = int(predecessor[w])
                var, sign = edge_var[(u, int(w))]
                step = dict(path[u])
                step[var] = step.get(var, 0.0) + sign
                path[int(w)] = step
            in_cycle.update(component_edges)
            for var in component_edges:
                a, b = edges[var]
                combo: dict[int, float] = {}
                for t, coef in path[at[b]].items():
                    combo[t] = combo.get(t, 0.0) + coef
                for t, coef in path[at[a]].items():
                    combo[t] = combo.get(t, 0.0) - coef
                tree_of[var] = [(t, coef) for t, coef in combo.items() if abs(coef) > 1e-12]
    tree_vars = {t for combo in tree_of.values() for t, _ in combo}
    latent = [v for v in range(n_vars) if v not in in_cycle or v in tree_vars]
    col = {v: j for j, v in enumerate(latent)}
    H = np.zeros((n_vars, len(latent)))
    for v in range(n_vars):
        if v in tree_of:
            for t, coef in tree_of[v]:
                H[v, col[t]] += coef
        else:
            H[v, col[v]] = 1.0
    return H, latent, sorted(in_cycle), [col[v] for v in sorted(tree_vars)]


def fit_chain_covariance(H: np.ndarray, prior: np.ndarray, target_var: np.ndarray, weight: np.ndarray,
                         prior_weight: float = 0.05) -> np.ndarray:
    """Covariance K (PSD) of tree-edge variables whose implied variances diag(H K H') match.

    K = L L' with L lower-triangular, fitted by weighted least squares on the relative
    variance errors, lightly pulled toward the prior covariance off the diagonal. The
    identities fix which variances are reachable; where the targets disagree (a published
    sum that is not the sum of the published parts) the fit splits the difference by weight.
    """
    from scipy.optimize import least_squares

    n = prior.shape[0]
    il = np.tril_indices(n)
    iu = np.triu_indices(n, 1)
    scale = np.sqrt(np.outer(np.diag(prior), np.diag(prior)))
    start = np.linalg.cholesky(prior + 1e-6 * np.diag(np.diag(prior)))[il]
    rows_w = weight / target_var

    def unpack(theta: np.ndarray) -> np.ndarray:
        L = np.zeros((n, n))
        L[il] = theta
        return L

    def residuals(theta: np.ndarray) -> np.ndarray:
        L = unpack(theta)
        K = L @ L.T
        implied = np.einsum("ij,jk,ik->i", H, K, H)
        return np.concatenate([weight * (implied / target_var - 1), prior_weight * ((K - prior) / scale)[iu]])

    def jacobian(theta: np.ndarray) -> np.ndarray:
        L = unpack(theta)
        # d(h' L L' h)/dL = 2 (h h' L); d K_ij / d L_ab = delta_ia L_jb + delta_ja L_ib
        HL = H @ L
        J1 = 2 * (H[:, :, None] * HL[:, None, :]) * rows_w[:, None, None]
        eye = np.eye(n)
        dK = eye[:, None, :, None] * L[None, :, None, :] + eye[None, :, :, None] * L[:, None, None, :]
        J2 = prior_weight * (dK / scale[:, :, None, None])[iu]
        return np.concatenate([J1[:, il[0], il[1]], J2[:, il[0], il[1]]])

    fit = least_squares(residuals, start, jac=jacobian, method="lm", ftol=1e-7, xtol=1e-7, max_nfev=400)
    L = unpack(fit.x)
    return L @ L.T


@dataclass
class GaussianModel:
    mset: MeasurementSet
    norms: dict[str, Norm]
    variable_of: np.ndarray  # (M,) latent variable of each measurement (a left/right pair shares one)
    offset: np.ndarray  # (M,) side mean minus the pair's mean, so each side keeps its own mean
    spread: np.ndarray  # (M,) side SD over the pair's SD, so each side keeps its own SD
    side_sign: np.ndarray  # (M,) +1 left, -1 right, 0 unpaired
    asym_group: np.ndarray  # (M,) which asymmetry draw a paired measure uses (-1: none)
    n_asym_groups: int
    H: np.ndarray  # (V, K): variables = H @ latent (identities hold by construction)
    latent_mean: np.ndarray  # (K,)
    factor: np.ndarray  # (K, K): latent covariance = factor @ factor.T
    mean: np.ndarray  # (V,) model mean of each variable
    sd: np.ndarray  # (V,) model SD of each variable, for truncation
    cov: np.ndarray  # (V, V)
    correlation_source: str

    @classmethod
    def build(cls, pop: Population, sex: str, base_values: dict[str, float], mset: MeasurementSet,
              pops: dict[str, Population] | None = None) -> "GaussianModel":
        norms = complete_norms(pop, sex, base_values, mset, pops)
        var_ids: list[str] = []
        variable_of = np.zeros(len(mset), dtype=int)
        for k, m in enumerate(mset.measurements):
            key = m.bilateral_id
            if key not in var_ids:
                var_ids.append(key)
            variable_of[k] = var_ids.index(key)
        n_vars = len(var_ids)
        members = [[k for k in range(len(mset)) if variable_of[k] == v] for v in range(n_vars)]
        mean = np.array([np.mean([norms[mset.ids[k]].mean for k in ks]) for ks in members])
        sd = np.array([np.mean([norms[mset.ids[k]].sd for k in ks]) for ks in members])
        offset = np.array([norms[m.id].mean - mean[variable_of[k]] for k, m in enumerate(mset.measurements)])
        spread = np.array([norms[m.id].sd / sd[variable_of[k]] for k, m in enumerate(mset.measurements)])
        side_sign = np.array([{"l": 1.0, "r": -1.0}.get(m.side, 0.0) for m in mset.measurements])
        paired = np.array([len(ks) > 1 for ks in members])
        # The asymmetry factor adds variance (sd^2 + mean^2) E[a^2] / 4: take it out beforehand.
        e = ASYMMETRY_SECOND_MOMENT / 4
        sd = np.where(paired, np.sqrt(np.maximum(sd**2 - mean**2 * e, 0.25 * sd**2) / (1 + e)), sd)

        pairs, source = correlation_pairs(pop, sex, pops)
        rho0 = general_size_correlation()
        corr = np.full((n_vars, n_vars), rho0)
        np.fill_diagonal(corr, 1.0)
        for (a, b), r in pairs.items():
            va, vb = _var_of(a, var_ids), _var_of(b, var_ids)
            if va is not None and vb is not None and va != vb:
                corr[va, vb] = corr[vb, va] = r
        corr = nearest_correlation(corr)
        cov = corr * np.outer(sd, sd)

        H, latent, cycle_vars, cycle_latent = chain_structure(mset, variable_of, n_vars)
        # Means: the latent values whose implied means fit every target mean (in SD units),
        # trusting measured norms over transferred ones over rule-derived ones.
        trust = np.array([max(min(TRUST[_derivation(norms[mset.ids[k]])] for k in ks),
                              LINK_TRUST if mset.measurements[ks[0]].role == "link" else 0.0) for ks in members])
        w = trust / sd
        latent_mean = np.linalg.lstsq(H * w[:, None], mean * w, rcond=None)[0]
        latent_cov = cov[np.ix_(latent, latent)].copy()
        if cycle_latent:
            K = fit_chain_covariance(H[np.ix_(cycle_vars, cycle_latent)],
                                     latent_cov[np.ix_(cycle_latent, cycle_latent)], np.diag(cov)[cycle_vars],
                                     trust[cycle_vars])
            latent_cov[np.ix_(cycle_latent, cycle_latent)] = K
            latent_cov = _shrink_cross_covariance(latent_cov, cycle_latent)
        latent_cov = _nearest_psd(latent_cov)
        w_, v_ = np.linalg.eigh(latent_cov)
        factor = v_ * np.sqrt(np.clip(w_, 0, None))
        var_cov = H @ latent_cov @ H.T
        # Paired measures on one cycle share an asymmetry draw, so each side's chain still
        # adds up (os-or = os-ps + ps-pi + pi-or on the left and on the right).
        asym_group = asymmetry_groups(H, cycle_latent, paired)[variable_of]
        n_asym_groups = int(asym_group.max()) + 1 if (asym_group >= 0).any() else 0
        # A side may scale its deviation only off the identities, which must add up per side.
        spread[np.isin(variable_of, cycle_vars)] = 1.0
        return cls(mset, norms, variable_of, offset, spread, side_sign, asym_group, n_asym_groups, H, latent_mean, factor,
                   H @ latent_mean, np.sqrt(np.clip(np.diag(var_cov), 0, None)), var_cov, source)

    ARRAYS = ("variable_of", "offset", "spread", "side_sign", "asym_group", "H", "latent_mean", "factor", "mean",
              "sd", "cov")

    @classmethod
    def cached(cls, pop: Population, sex: str, base_values: dict[str, float], mset: MeasurementSet,
               pops: dict[str, Population]) -> "GaussianModel":
        """`build`, through the disk cache, keyed by everything the model depends on."""
        key = key_of({"version": MODEL_VERSION, "pop": pop.id, "sex": sex,
                      "pops": {p.id: p.version for p in pops.values()},
                      "base": {k: round(v, 6) for k, v in sorted(base_values.items())},
                      "measurements": file_digest(MEASUREMENT_FILE)})
        built: list[GaussianModel] = []

        def build() -> dict[str, np.ndarray]:
            built.append(cls.build(pop, sex, base_values, mset, pops))
            model = built[0]
            return {"n_asym_groups": np.array(model.n_asym_groups),
                    "correlation_source": np.array(model.correlation_source),
                    **{name: getattr(model, name) for name in cls.ARRAYS}}

        arrays = cached_arrays("models", f"gaussian-{key}", build)
        if built:
            return built[0]
        return cls(mset, complete_norms(pop, sex, base_values, mset, pops), n_asym_groups=int(arrays["n_asym_groups"]),
                   correlation_source=str(arrays["correlation_source"]), **{name: arrays[name] for name in cls.ARRAYS})

    def model_mean(self) -> np.ndarray:
        """Expected value (M,) of each measurement."""
        return self.mean[self.variable_of] + self.offset

    def model_sd(self) -> np.ndarray:
        """Untruncated SD (M,) of each measurement, asymmetry included."""
        mu = self.model_mean()
        s = self.sd[self.variable_of] * self.spread
        e = np.where(self.side_sign != 0, ASYMMETRY_SECOND_MOMENT / 4, 0.0)
        return np.sqrt(s**2 * (1 + e) + mu**2 * e)

    def sample(self, rng: np.random.Generator, truncate_sd: float) -> np.ndarray:
        # Truncation at +/- k SD along every principal axis of the distribution: each
        # independent normal is redrawn until it lies within k. Unlike rejecting whole
        # members when any one measure strays (which trims large heads and so every
        # correlated measure with them), this leaves correlations intact and narrows
        # every SD by the same factor (1.3 % at k = 3).
        z = rng.standard_normal(len(self.latent_mean))
        for _attempt in range(1000):
            out = np.abs(z) > truncate_sd
            if not out.any():
                break
            z[out] = rng.standard_normal(int(out.sum()))
        else:
            raise CrowdfaceError(f"could not draw a member within +/- {truncate_sd} SD; use a larger --truncate")
        x = self.H @ (self.latent_mean + self.factor @ z)
        # Per asymmetry group (a pair, or the pairs on one identity cycle; the thesis uses one
        # per facial region): PAR = [lo, hi] with lo < 0 < hi inside +/- 5 %, a draw a inside
        # it, split +a/2 and -a/2 between the sides (the thesis scales one side by all of a).
        lo = -ASYMMETRY_LIMIT * rng.random(self.n_asym_groups)
        hi = ASYMMETRY_LIMIT * rng.random(self.n_asym_groups)
        a = lo + (hi - lo) * rng.random(self.n_asym_groups)
        factor = np.ones(len(self.mset))
        paired = self.asym_group >= 0
        factor[paired] = 1 + self.side_sign[paired] * a[self.asym_group[paired]] / 2
        centre = self.mean[self.variable_of]
        values = (centre + self.offset + self.spread * (x[self.variable_of] - centre)) * factor
        return bound_asymmetry(values, self.mset.left_rows, self.mset.right_rows)


def asymmetry_groups(H: np.ndarray, cycle_latent: list[int], paired: np.ndarray) -> np.ndarray:
    """Per variable, its asymmetry draw (-1 when unpaired): paired variables that share a
    latent tree edge are one group, so each side's identity chain still adds up."""
    n = len(H)
    rows, cols = [], []
    for j in cycle_latent:
        nz = [int(i) for i in np.nonzero(np.abs(H[:, j]) > 1e-9)[0] if paired[i]]
        rows += nz[:1] * (len(nz) - 1)
        cols += nz[1:]
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _count, label = connected_components(graph, directed=False)
    # Number the groups of paired variables 0, 1, ... in order of their first variable.
    first = {}
    for v in np.where(paired)[0]:
        first.setdefault(int(label[v]), len(first))
    return np.array([first[int(label[v])] if paired[v] else -1 for v in range(n)], dtype=int)


def bound_asymmetry(values: np.ndarray, left: np.ndarray, right: np.ndarray,
                    limit: float = ASYMMETRY_LIMIT) -> np.ndarray:
    """Where a pair's own left/right difference (published side means) plus the drawn
    asymmetry exceeds the limit, pull both sides to the limit around their mean."""
    L, R = values[left], values[right]
    excess = np.abs(L - R) / np.maximum(L, R) > limit
    if excess.any():
        m = (L[excess] + R[excess]) / 2
        h = limit / (2 - limit) * np.sign(L[excess] - R[excess])
        values = values.copy()
        values[left[excess]] = m * (1 + h)
        values[right[excess]] = m * (1 - h)
    return values


def _shrink_cross_covariance(cov: np.ndarray, block: list[int]) -> np.ndarray:
    """Scale the covariances between `block` and the rest until the matrix is positive
    semi-definite; the variances (and the block's own structure) are kept exactly."""
    inside = np.zeros(len(cov), bool)
    inside[block] = True
    cross = np.outer(inside, ~inside) | np.outer(~inside, inside)
    tolerance = -1e-9 * np.abs(np.diag(cov)).max()
    for factor in np.linspace(1.0, 0.0, 21):
        trial = np.where(cross, cov * factor, cov)
        if np.linalg.eigvalsh(trial).min() >= tolerance:
            return trial
    return trial


def _nearest_psd(cov: np.ndarray, floor: float = 1e-9) -> np.ndarray:
    w, v = np.linalg.eigh((cov + cov.T) / 2)
    return (v * np.maximum(w, floor * max(w.max(), 1.0))) @ v.T


def _var_of(measure_id: str, var_ids: list[str]) -> int | None:
    key = measure_id[:-2] if measure_id.endswith(("_l", "_r")) else measure_id
    return var_ids.index(key) if key in var_ids else None


# ---------------------------------------------------------------- the crowd

@dataclass
class MemberDraw:
    index: int
    sex: str
    population: str
    values: np.ndarray  # (M,) mm, in measurement-set order


class CrowdSampler:
    """Samples members of one crowd request; models are built once per population and sex."""

    def __init__(self, size: int, female_percent: float, mix: dict[str, float], seed: int,
                 sampler: str, base_values: dict[str, float], pops: dict[str, Population],
                 truncate_sd: float = 3.0, mset: MeasurementSet | None = None):
        if sampler not in SAMPLERS:
            raise CrowdfaceError(f"unknown sampler '{sampler}' (use {' or '.join(SAMPLERS)})")
        if not (np.isfinite(truncate_sd) and truncate_sd > 0):
            raise CrowdfaceError(f"--truncate must be a positive number of SDs, got {truncate_sd}")
        validate_request(size, female_percent, mix, pops)
        self.mset = mset or load_measurement_set()
        missing = [m for m in self.mset.ids if m not in base_values]
        if missing:
            raise CrowdfaceError(f"base values lack {', '.join(missing[:5])}")
        self.seed, self.sampler, self.truncate_sd = int(seed), sampler, float(truncate_sd)
        self.table = demographics(size, female_percent, mix, self.seed)
        self.base_values, self.pops = base_values, pops
        self._models: dict[tuple[str, str], object] = {}

    def model(self, pop_id: str, sex: str):
        key = (pop_id, sex)
        if key not in self._models:
            pop = self.pops[pop_id]
            if self.sampler == "thesis":
                self._models[key] = ThesisModel.build(pop, sex, self.base_values, self.mset)
            else:
                self._models[key] = GaussianModel.cached(pop, sex, self.base_values, self.mset, self.pops)
        return self._models[key]

    def member(self, index: int, stream: int = MEASURE_STREAM) -> MemberDraw:
        """Member `index`; another `stream` re-rolls it reproducibly (the studio's re-roll)."""
        sex, pop_id = self.table[index]
        model = self.model(pop_id, sex)
        rng = member_rng(self.seed, index, stream)
        values = model.sample(rng) if isinstance(model, ThesisModel) else model.sample(rng, self.truncate_sd)
        return MemberDraw(index, sex, pop_id, values)

    def members(self, indices=None) -> list[MemberDraw]:
        indices = range(len(self.table)) if indices is None else indices
        return [self.member(i) for i in indices]



def _derivation(norm: Norm) -> str:
    return norm.method if norm.derived else "data"
