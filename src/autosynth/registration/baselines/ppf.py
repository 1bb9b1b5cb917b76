"""Point pair feature voting (Drost, Ulrich, Navab, Ilic, "Model Globally, Match Locally:
Efficient and Robust 3D Object Recognition", CVPR 2010) with ICP refinement, as the
BOP entry "PPF_3D_ICP"; implemented from the paper in NumPy, ICP by Open3D.

For oriented points ``(m1, n1), (m2, n2)`` with ``d = m2 - m1`` the point pair feature is
``F = (||d||, angle(n1, d), angle(n2, d), angle(n1, n2))``, quantised with the distance
step ``dist_ratio`` x diameter and the angle step ``2 pi / angle_bins``.

* **Model (source) table.** The source is voxel down-sampled (one voxel = the distance
  step), normals are estimated (Open3D) and oriented outward, and the points are thinned
  to a minimum distance of one step (as Drost samples the model); every ordered pair is
  hashed by its quantised feature, storing the reference point and the angle
  ``alpha_m`` of ``m2`` about the x axis once ``m1`` is moved to the origin and ``n1``
  rotated onto +x.
* **Voting.** For each scene reference point ``s_r`` (a seeded ``ref_fraction`` of the
  down-sampled target) and every scene point within the model diameter, the matching
  model pairs vote for ``(m_r, alpha = alpha_s - alpha_m)`` in a 2D accumulator
  (model point x ``angle_bins``); the peak of each reference point is a pose
  ``T = T_s^-1 R_x(alpha) T_m``.
* **Clustering.** Poses are clustered greedily (rotation within ``cluster_angle_deg``,
  translation within ``cluster_ratio`` x diameter); a cluster's score is its summed
  votes and its pose the vote-weighted average.
* **Refinement.** The best ``refine_top`` clusters are refined with Open3D
  point-to-plane ICP and the one explaining most target points wins.

Normals of the target are oriented ``"camera"`` (towards the origin: a depth view in the
camera frame), ``"outward"`` (away from the centroid: a whole object) or ``"auto"``
(camera when every point has z > 0 and the cloud is farther from the origin than its
own diameter, else outward). The result is ``failed=True`` when no model pair matches,
or when the refined pose explains fewer than ``min_score`` of the target points.

Measured success rates (README, asserted in ``tests/registration/baselines/test_ppf.py``): on the LM-O ape,
full overlap and a 60% plane cut each recover the pose (rotation < 2 deg, translation
< 1% of the diameter) in at least 4 of 5 random poses (measured 10/10 for full pairs,
60% cuts and camera depth views in ``benchmarks/bench_global.py --sweep``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ...array_checks import check_shape
from ...seeding import rng as make_rng
from ..base import RegistrationResult, Timer, params_factory, register_method
from .clouds import prepare, target_orientation
from .parts import Composed, as_float, check_choice, check_count, checked_pair, most_explained


# ---------------------------------------------------------------------------- features
def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in [0, pi] between rows of a and b (N, 3), robust near 0 and pi."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def pair_features(p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Point pair features (N, 4): ``(||d||, angle(n1, d), angle(n2, d), angle(n1, n2))``.

    Args: points and unit normals, each (N, 3); ``d = p2 - p1``. Distances in metres,
    angles in radians in [0, pi].
    """
    dims = check_shape(p1, "N 3", "p1")
    check_shape(n1, "N 3", "n1", dims)
    check_shape(p2, "N 3", "p2", dims)
    check_shape(n2, "N 3", "n2", dims)
    d = p2 - p1
    return np.stack([np.linalg.norm(d, axis=-1), _angle(n1, d), _angle(n2, d), _angle(n1, n2)], axis=-1)


def align_to_x(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Transforms (N, 4, 4) moving point ``p`` to the origin and rotating normal ``n`` onto +x."""
    check_shape(n, "N 3", "n", check_shape(p, "N 3", "p"))
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(n, x)
    s = np.linalg.norm(axis, axis=-1)
    c = n[:, 0]
    # Rodrigues with K = [axis]_x unnormalised: R = I + K + K^2 (1 - c) / s^2
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -axis[:, 2], axis[:, 1]
    K[:, 1, 0], K[:, 1, 2] = axis[:, 2], -axis[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -axis[:, 1], axis[:, 0]
    small = s < 1e-9
    f = np.where(small, 0.5, (1.0 - c) / np.where(small, 1.0, s**2))
    R = np.eye(3)[None] + K + (K @ K) * f[:, None, None]
    flip = small & (c < 0)  # n = -x: rotate pi about z
    R[flip] = np.diag([-1.0, -1.0, 1.0])
    T = np.tile(np.eye(4), (len(n), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = -np.einsum("nij,nj->ni", R, p)
    return T


def alpha_angles(p1: np.ndarray, n1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Angle (N,) of ``p2`` about +x, in (-pi, pi], after ``align_to_x(p1, n1)``: atan2(z, y)."""
    dims = check_shape(p1, "N 3", "p1")
    check_shape(n1, "N 3", "n1", dims)
    check_shape(p2, "N 3", "p2", dims)
    T = align_to_x(p1, n1)
    q = np.einsum("nij,nj->ni", T[:, :3, :3], p2) + T[:, :3, 3]
    return np.arctan2(q[:, 2], q[:, 1])


def rot_x(alpha: np.ndarray) -> np.ndarray:
    """Rotations (N, 4, 4) by ``alpha`` (N,) radians about +x."""
    check_shape(alpha, "N", "alpha")
    c, s = np.cos(alpha), np.sin(alpha)
    T = np.tile(np.eye(4), (len(alpha), 1, 1))
    T[:, 1, 1], T[:, 1, 2], T[:, 2, 1], T[:, 2, 2] = c, -s, s, c
    return T


def pose_from_pair(m: np.ndarray, nm: np.ndarray, s: np.ndarray, ns: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) ``T_s^-1 R_x(alpha) T_m`` mapping model reference points onto scene ones."""
    dims = check_shape(m, "N 3", "m")
    check_shape(nm, "N 3", "nm", dims)
    check_shape(s, "N 3", "s", dims)
    check_shape(ns, "N 3", "ns", dims)
    check_shape(alpha, "N", "alpha", dims)
    Tm = align_to_x(m, nm)
    Ts = align_to_x(s, ns)
    Ts_inv = np.tile(np.eye(4), (len(s), 1, 1))
    Rt = np.swapaxes(Ts[:, :3, :3], 1, 2)
    Ts_inv[:, :3, :3] = Rt
    Ts_inv[:, :3, 3] = s
    return Ts_inv @ rot_x(alpha) @ Tm


# ---------------------------------------------------------------------------- model table
@dataclasses.dataclass
class ModelTable:
    """Hash table of the model's point pairs, as sorted arrays.

    Attributes:
        points, normals: (M, 3) down-sampled model.
        keys: (P,) int64 sorted quantised feature keys of all ordered pairs.
        ref: (P,) int64 index of each pair's reference point.
        alpha: (P,) float64 alpha_m of each pair (radians).
        dist_step, angle_step: quantisation (metres, radians).
    """

    points: np.ndarray
    normals: np.ndarray
    keys: np.ndarray
    ref: np.ndarray
    alpha: np.ndarray
    dist_step: float
    angle_step: float


def quantise(feat: np.ndarray, dist_step: float, angle_step: float) -> np.ndarray:
    """Integer keys (N,) of features (N, 4)."""
    check_shape(feat, "N 4", "feat")
    na = int(np.ceil(np.pi / angle_step)) + 1
    q = np.empty(feat.shape, dtype=np.int64)
    q[:, 0] = np.floor(feat[:, 0] / dist_step)
    q[:, 1:] = np.minimum(np.floor(feat[:, 1:] / angle_step), na - 1)
    return ((q[:, 0] * na + q[:, 1]) * na + q[:, 2]) * na + q[:, 3]


def build_model(points: np.ndarray, normals: np.ndarray, dist_step: float, angle_step: float) -> ModelTable:
    """Hash every ordered pair (i != j) of the model (M, 3) with normals (M, 3)."""
    check_shape(normals, "M 3", "normals", check_shape(points, "M 3", "points"))
    m = len(points)
    Ta = align_to_x(points, normals)  # one alignment per reference point
    keys_l, ref_l, alpha_l = [], [], []
    for s in range(0, m, 128):
        i = np.arange(s, min(m, s + 128))
        ii = np.repeat(i, m)
        jj = np.tile(np.arange(m), len(i))
        keep = ii != jj
        ii, jj = ii[keep], jj[keep]
        feat = pair_features(points[ii], normals[ii], points[jj], normals[jj])
        keys_l.append(quantise(feat, dist_step, angle_step))
        q = np.einsum("nij,mj->nmi", Ta[i, :3, :3], points) + Ta[i, None, :3, 3]  # (B, M, 3)
        q = q.reshape(-1, 3)[keep]
        alpha_l.append(np.arctan2(q[:, 2], q[:, 1]))
        ref_l.append(ii.astype(np.int64))
    keys = np.concatenate(keys_l)
    order = np.argsort(keys, kind="stable")
    return ModelTable(points, normals, keys[order], np.concatenate(ref_l)[order],
                      np.concatenate(alpha_l)[order], dist_step, angle_step)


def vote(table: ModelTable, scene: np.ndarray, scene_normals: np.ndarray, refs: np.ndarray,
         max_dist: float, angle_bins: int, batch: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Votes of scene reference points ``refs`` (R,) indices: the peak of each one's accumulator.

    Every scene point within ``max_dist`` of a reference forms a pair with it; each model
    pair with the same quantised feature votes for ``(m_r, alpha_s - alpha_m)``.
    Returns poses (R', 4, 4) and votes (R',) for the reference points with any match.
    """
    dims = check_shape(scene, "N 3", "scene")
    check_shape(scene_normals, "N 3", "scene_normals", dims)
    check_shape(refs, "R", "refs")
    tree = cKDTree(scene)
    nbrs = tree.query_ball_point(scene[refs], r=max_dist)
    m = len(table.points)
    cells = m * angle_bins
    Ts = align_to_x(scene[refs], scene_normals[refs])
    poses, votes = [], []
    for s0 in range(0, len(refs), batch):
        rr = np.arange(s0, min(len(refs), s0 + batch))  # positions in refs
        lens = np.array([len(nbrs[k]) for k in rr])
        if lens.sum() == 0:
            continue
        loc = np.repeat(np.arange(len(rr)), lens)  # local reference of each scene pair
        nb = np.concatenate([np.asarray(nbrs[k], dtype=np.int64) for k in rr])
        r_idx = refs[rr][loc]
        keep = nb != r_idx
        loc, nb, r_idx = loc[keep], nb[keep], r_idx[keep]
        keys = quantise(pair_features(scene[r_idx], scene_normals[r_idx], scene[nb], scene_normals[nb]),
                        table.dist_step, table.angle_step)
        T = Ts[rr][loc]
        q = np.einsum("nij,nj->ni", T[:, :3, :3], scene[nb]) + T[:, :3, 3]
        a_s = np.arctan2(q[:, 2], q[:, 1])
        lo = np.searchsorted(table.keys, keys, side="left")
        cnt = np.searchsorted(table.keys, keys, side="right") - lo
        total = int(cnt.sum())
        if total == 0:
            continue
        start = np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
        idx = start + np.arange(total)
        alpha = np.mod(np.repeat(a_s, cnt) - table.alpha[idx], 2 * np.pi)
        abin = np.minimum((alpha * (angle_bins / (2 * np.pi))).astype(np.int64), angle_bins - 1)
        vloc = np.repeat(loc, cnt)
        cell = vloc * cells + table.ref[idx] * angle_bins + abin
        acc = np.bincount(cell, minlength=len(rr) * cells).reshape(len(rr), cells)
        best = np.argmax(acc, axis=1)
        # alpha of each peak: circular mean of the votes that fell in the winning cell
        win = cell == vloc * cells + best[vloc]
        c = np.bincount(vloc[win], weights=np.cos(alpha[win]), minlength=len(rr))
        sn = np.bincount(vloc[win], weights=np.sin(alpha[win]), minlength=len(rr))
        ok = acc[np.arange(len(rr)), best] > 0
        if not ok.any():
            continue
        mr = best[ok] // angle_bins
        r = refs[rr[ok]]
        poses.append(pose_from_pair(table.points[mr], table.normals[mr], scene[r], scene_normals[r],
                                    np.arctan2(sn[ok], c[ok])))
        votes.append(acc[np.arange(len(rr)), best][ok].astype(np.float64))
    if not poses:
        return np.zeros((0, 4, 4)), np.zeros(0)
    return np.concatenate(poses), np.concatenate(votes)


def _mean_rotation(Rs: np.ndarray, w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(Rs).as_quat()
    M = np.einsum("n,ni,nj->ij", w, q, q)  # sign-invariant quaternion average
    return Rotation.from_quat(np.linalg.eigh(M)[1][:, -1]).as_matrix()


def cluster_poses(poses: np.ndarray, votes: np.ndarray, max_angle_deg: float, max_trans: float
                  ) -> list[tuple[float, np.ndarray, int]]:
    """Greedy pose clustering; returns ``(score, mean pose 4x4, size)`` by decreasing score.

    Poses are visited by decreasing votes; each joins the first cluster whose seed pose
    is within ``max_angle_deg`` and ``max_trans`` metres, or starts a new one.
    """
    check_shape(votes, "P", "votes", check_shape(poses, "P 4 4", "poses"))
    order = np.argsort(-votes, kind="stable")
    seeds: list[int] = []
    members: list[list[int]] = []
    cos_thr = np.cos(np.radians(max_angle_deg))
    for k in order:
        placed = False
        if seeds:
            S = poses[seeds]
            tr = np.einsum("nij,ij->n", S[:, :3, :3], poses[k, :3, :3])  # trace(R_s^T R_k)
            ok = ((tr - 1) / 2 >= cos_thr) & (np.linalg.norm(S[:, :3, 3] - poses[k, :3, 3], axis=1) <= max_trans)
            hit = np.nonzero(ok)[0]
            if len(hit):
                members[hit[0]].append(k)
                placed = True
        if not placed:
            seeds.append(k)
            members.append([k])
    out = []
    for mem in members:
        w = votes[mem]
        T = np.eye(4)
        T[:3, :3] = _mean_rotation(poses[mem, :3, :3], w)
        T[:3, 3] = np.average(poses[mem, :3, 3], axis=0, weights=w)
        out.append((float(w.sum()), T, len(mem)))
    out.sort(key=lambda x: -x[0])
    return out


# ---------------------------------------------------------------------------- method
class VotingPair(NamedTuple):
    """A checked (source, target) pair of a voting method with its ``diameter`` (metres),
    distance ``step`` (metres) and the target's normal orientation ``orient``."""

    source: np.ndarray
    target: np.ndarray
    diameter: float
    step: float
    orient: str


@dataclasses.dataclass
class Voting(Composed):
    """The parameters PPF voting methods share (`PPF`, and OpenCV's `PPFOpenCV`, which mirrors
    them so that one setting compares the two); see `PPF` for their meaning."""

    dist_ratio: float = 0.05
    angle_bins: int = 30
    ref_fraction: float = 0.2
    normal_ratio: float = 2.0
    target_normals: str = "auto"
    cluster_ratio: float = 0.1
    refine_top: int = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        for k in ("dist_ratio", "normal_ratio", "cluster_ratio"):
            setattr(self, k, as_float(f"{self.name}.{k}", getattr(self, k)))
        self.ref_fraction = as_float(f"{self.name}.ref_fraction", self.ref_fraction, high=1.0)
        check_count(f"{self.name}.angle_bins", self.angle_bins, low=4)
        check_count(f"{self.name}.refine_top", self.refine_top)
        check_choice(f"{self.name}.target_normals", self.target_normals, ("auto", "camera", "outward"))

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Register ``source`` (model, N x 3) to ``target`` (M x 3), metres (the method's
        module docstring says how); a degenerate pair fails with the reason."""
        timer = Timer()
        src, tgt, why = checked_pair(self.name, source, target)
        if why:
            return RegistrationResult.failure(timer, {"reason": why})
        d = self.verification.object_diameter(src)
        pair = VotingPair(src, tgt, d, self.dist_ratio * d, target_orientation(self.target_normals, tgt, d))
        return self._match(pair, timer)

    def _match(self, pair: VotingPair, timer: Timer) -> RegistrationResult:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclasses.dataclass
class PPF(Voting):
    """Drost PPF voting + ICP. Lengths are fractions of the source (model) diameter.

    Parameters:
        diameter: model diameter (metres); None = largest pairwise distance of the source.
        dist_ratio: distance step and sampling voxel (x diameter), default 0.05 (paper).
        angle_bins: angle quantisation 2 pi / angle_bins, default 30 (12 degrees, paper).
        ref_fraction: fraction of down-sampled target points used as references (0.2).
        normal_ratio: normal estimation radius in voxels (2.0).
        target_normals: ``"auto"`` | ``"camera"`` | ``"outward"`` (see module docstring).
        cluster_angle_deg, cluster_ratio: pose-cluster thresholds (24 deg, 0.1 x diameter).
        refine_top: clusters refined by ICP (3). icp_ratio: ICP distance (x diameter, 0.03).
        max_model_points: cap on the sampled model (the table holds M^2 pairs); a larger
            sample is cut to a seeded random subset of this size (2000).
        min_score: fraction of target points within ``icp_ratio`` x diameter of the
            refined model below which the result is ``failed=True`` (0.6; lower it when the
            target holds clutter or outliers).
        icp: run the ICP refinement (default True; False = voting and clustering only).
        seed: seed of the reference-point subset.
    """

    cluster_angle_deg: float = 24.0
    max_model_points: int = 2000
    seed: int = 0
    name: str = "ppf"

    def __post_init__(self) -> None:
        super().__post_init__()
        self.cluster_angle_deg = as_float("ppf.cluster_angle_deg", self.cluster_angle_deg)
        check_count("ppf.max_model_points", self.max_model_points, low=3)

    def _match(self, pair: VotingPair, timer: Timer) -> RegistrationResult:
        """Vote, cluster, refine and verify on a checked pair (see the module docstring)."""
        src, tgt, d, step, orient = pair
        with timer("model"):
            table, n_model = self._model_table(src, step)
        with timer("scene"):
            scn = prepare(tgt, step, self.normal_ratio * step, orient=orient, min_distance=step)
            g = make_rng(self.seed, "ppf-refs")
            nref = max(1, int(round(self.ref_fraction * len(scn.points))))
            refs = np.sort(g.choice(len(scn.points), size=min(nref, len(scn.points)), replace=False))
        with timer("vote"):
            poses, votes = vote(table, scn.points, scn.normals, refs, d, int(self.angle_bins))
        info = {"diameter": d, "model_points": n_model, "scene_points": int(len(scn.points)),
                "references": int(len(refs)), "target_normals": orient}
        if len(poses) == 0:
            info["reason"] = "no model pair matched any scene pair"
            return RegistrationResult.failure(timer, info)
        with timer("cluster"):
            clusters = cluster_poses(poses, votes, self.cluster_angle_deg, self.cluster_ratio * d)
        info.update(clusters=len(clusters), best_votes=clusters[0][0])
        tol = self.refinement.ratio * d
        top = clusters[: int(self.refine_top)]
        with timer("refine"):
            refined = [T for _, T, _ in top]
            if self.refinement.enabled:
                tgt_pcd = prepare(tgt, 0.5 * step, self.normal_ratio * step, orient=orient).pcd
                refined = [self.refinement.run(src, tgt_pcd, T, tol).pose for T in refined]
            k, explained = most_explained(refined, src, scn.points, tol)
        info.update(cluster_votes=top[k][0], cluster_size=top[k][2])
        return self.verification.result(timer, refined[k], explained, info)

    def _model_table(self, src: np.ndarray, step: float) -> tuple[ModelTable, int]:
        """The hashed pairs of the sampled model (a seeded subset of at most
        ``max_model_points``) and the number of sampled model points."""
        mod = prepare(src, step, self.normal_ratio * step, orient="outward", min_distance=step)
        if len(mod.points) > int(self.max_model_points):
            keep = np.sort(make_rng(self.seed, "ppf-model").choice(len(mod.points), int(self.max_model_points),
                                                                    replace=False))
            mod.points, mod.normals = mod.points[keep], mod.normals[keep]
        table = build_model(mod.points, mod.normals, step, 2 * np.pi / int(self.angle_bins))
        return table, int(len(mod.points))


@register_method("ppf")
def make_ppf(arg: str | None = None, **kwargs) -> PPF:
    """Factory for ``get_method("ppf", **params)``; see `PPF` for the parameters."""
    return params_factory(PPF, "ppf", arg, kwargs)
