"""A large crowd's gallery: members grouped into clusters of similar faces, each cluster drawn
as one shared bust (its representative, a real member) instanced at every member's place
(EXT_mesh_gpu_instancing). A crowd of 100,000 then loads as GALLERY_CLUSTERS meshes instead of
100,000, at the price of showing each member with its cluster's face; the member files stay
exact.

Members are grouped by sex and skin tone first (the two things seen from afar, and what a
shared mesh and material cannot vary), then by face: k-means (scipy's kmeans2) on the
leading principal components of their landmark configurations, with clusters shared out in
proportion to each group's size. The clustering depends on the crowd alone (its seed, its
landmarks), never on how many processes write it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2

from crowdface.anthropometry.streams import member_rng

# Crowds up to this many members get one bust per member (what an artist browses: issue 12's
# gallery is to stay interactive at 1,000); larger ones are clustered into this many busts, so
# the gallery stays about the size of a 1,000-member one (122 MB plain at level 0) whatever
# the crowd's size.
GALLERY_CLUSTERS = 1000
# Principal components of the landmark configurations the clusters are sought in: the first
# 16 carry most of a face's variance (head size, face height and width, nose, jaw), and
# k-means on 192 coordinates took 12 times as long.
CLUSTER_COMPONENTS = 16
# k-means iterations (scipy's default is 10; the assignment barely changes after that).
CLUSTER_ITERATIONS = 10
# At most this many members in the principal components' fit (the fit's cost, not its quality,
# grows with the crowd).
PCA_SAMPLE = 5000
CLUSTER_STREAM = 0x434C5553  # "CLUS": the clustering's own random stream, from the crowd's seed


@dataclass(frozen=True)
class Clusters:
    """Each member's cluster (N,) and each cluster's representative member (K,), by index."""

    of_member: np.ndarray
    representatives: np.ndarray

    def __len__(self) -> int:
        return len(self.representatives)


def cluster_members(landmarks: np.ndarray, sexes: Sequence[str], skins: Sequence[str], count: int,
                    seed: int) -> Clusters:
    """About `count` clusters of members with landmarks (N, L, 3) mm, within each (sex, skin)
    group (its share of `count`, rounded, and at least one); each cluster's representative is
    the member nearest its centre."""
    n = len(landmarks)
    groups: dict[tuple[str, str], list[int]] = {}
    for i, key in enumerate(zip(sexes, skins)):
        groups.setdefault(key, []).append(i)
    of_member = np.zeros(n, dtype=np.int64)
    representatives: list[int] = []
    rng = member_rng(seed, 0, CLUSTER_STREAM)
    for key in sorted(groups):
        rows = np.array(groups[key])
        k = max(1, min(len(rows), round(count * len(rows) / n)))
        features = landmarks[rows].reshape(len(rows), -1)
        features = features - features.mean(axis=0)
        if k == len(rows):
            labels = np.arange(k)
        else:
            fit = features[:: max(1, len(rows) // PCA_SAMPLE)]
            _s, _v, axes = np.linalg.svd(fit, full_matrices=False)
            features = features @ axes[:CLUSTER_COMPONENTS].T
            _centres, labels = kmeans2(features, k, iter=CLUSTER_ITERATIONS, minit="points", seed=rng)
        for label in np.unique(labels):  # an emptied cluster is dropped
            mine = np.flatnonzero(labels == label)
            centre = features[mine].mean(axis=0)
            of_member[rows[mine]] = len(representatives)
            representatives.append(int(rows[mine[np.argmin(((features[mine] - centre) ** 2).sum(axis=1))]]))
    return Clusters(of_member, np.array(representatives, dtype=np.int64))
