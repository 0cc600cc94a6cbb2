"""Synthetic non-rigid partial matching pairs (no downloads).

Each pair is built from one procedural shape:

1. A *dense surface* S (K points with ids) of a random shape, normalised to radius 1 about
   its centroid: a superquadric, a star-shaped blob (sphere with random bumps and dents), or
   an articulated body (ellipsoid torso with 2-4 ellipsoid limbs on joints).
2. A smooth non-rigid deformation D: for articulated shapes a change of every joint angle
   (piecewise rigid) and, for all shapes, a sum of a few Gaussian RBF displacement fields;
   then a random rigid motion T (rotation up to ``max_rot_deg`` about a random axis, a small
   translation). The target surface is S' = T(D(S)).
3. Two partial views: a view crop keeps the fraction ``keep`` of S whose points lie furthest
   along a view direction; A's crop on S with direction v_A, B's crop on D(S) with v_B. The
   angle between v_A and v_B sets the overlap ratio |crop_A & crop_B| / |crop_A| (4DMatch's
   definition: the part of the source visible in the target). Pairs with overlap >= 0.45 form
   the high-overlap split ("match", like 4DMatch), pairs in [min_overlap, 0.45) the
   low-overlap split ("lomatch", like 4DLoMatch).
4. Sampling: A takes N ids uniformly from its crop; B takes every A id inside the overlap
   (same surface point, the ground truth) and fills up to M from the rest of its crop, so
   both clouds have the same density. Gaussian sensor noise is added to both point sets and
   both are shuffled.

Ground truth per pair: ``gt`` (G, 2) local (a, b) index pairs of points of A and B that come
from the same surface point (only inside the overlap), and ``flow_a`` (N, 3): the noiseless
position every A point has on the target side, W_gt(p), used by IR and NFMR.

All randomness comes from ``numpy.random.default_rng`` seeded per pair from the data seed,
the split name and the pair index, so the sets are fixed and train/test use disjoint shapes.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Optional

import numpy as np

HIGH_OVERLAP = 0.45
SHAPES = ("superquadric", "blob", "articulated")


@dataclasses.dataclass
class DataConfig:
    n_points: int = 192        # N = M points per cloud
    dense_points: int = 768    # K, the dense surface
    keep: tuple = (0.5, 0.65)  # crop fraction range
    min_overlap: float = 0.15  # low-overlap split lower bound (and training pairs)
    noise: float = 0.01        # sensor noise sigma (shape radius = 1)
    max_rot_deg: float = 45.0
    max_trans: float = 0.1
    rbf_count: tuple = (2, 4)
    rbf_amp: float = 0.2       # displacement amplitude of one RBF field
    rbf_width: tuple = (0.35, 0.7)
    joint_deg: float = 35.0    # articulated: max change of a joint angle
    n_train: int = 256
    n_test: int = 48           # per split
    seed: int = 0


# --------------------------------------------------------------------------- geometry
def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True).clip(1e-12)


def _random_rotation(rng, max_deg):
    axis = _unit(rng.normal(size=3))
    ang = math.radians(max_deg) * rng.uniform(0, 1)
    return _axis_angle(axis, ang)


def _axis_angle(axis, ang):
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * (k @ k)


def _fps(x, k, rng):
    """Farthest point sampling of k rows of x (uniform spacing on the surface)."""
    n = x.shape[0]
    idx = np.empty(k, dtype=np.int64)
    idx[0] = rng.integers(n)
    d = np.full(n, np.inf)
    xt = np.ascontiguousarray(x.T)
    for i in range(1, k):
        c = x[idx[i - 1]]
        np.minimum(d, (xt[0] - c[0]) ** 2 + (xt[1] - c[1]) ** 2 + (xt[2] - c[2]) ** 2, out=d)
        idx[i] = int(np.argmax(d))
    return idx


def _sphere(rng, n):
    return _unit(rng.normal(size=(n, 3)))


def _spow(x, e):
    return np.sign(x) * np.abs(x) ** e


def superquadric(rng, n):
    eta = rng.uniform(-math.pi / 2, math.pi / 2, n)
    om = rng.uniform(-math.pi, math.pi, n)
    e1, e2 = rng.uniform(0.3, 1.6, 2)
    a = rng.uniform(0.5, 1.0, 3)
    ce, se = np.cos(eta), np.sin(eta)
    x = np.stack([a[0] * _spow(ce, e1) * _spow(np.cos(om), e2),
                  a[1] * _spow(ce, e1) * _spow(np.sin(om), e2),
                  a[2] * _spow(se, e1)], 1)
    return x, np.zeros(n, dtype=np.int64)


def blob(rng, n):
    u = _sphere(rng, n)
    r = np.ones(n)
    for _ in range(rng.integers(3, 7)):
        d = _unit(rng.normal(size=3))
        w = rng.uniform(0.15, 0.5)
        r += rng.uniform(-0.35, 0.5) * np.exp(-(1 - u @ d) / w)
    x = u * r.clip(0.3)[:, None] * rng.uniform(0.6, 1.0, 3)
    return x, np.zeros(n, dtype=np.int64)


def articulated(rng, n, parts: Optional[list] = None):
    """Torso ellipsoid with limbs; returns points, part ids and the joint list in ``parts``."""
    k = int(rng.integers(2, 5))
    body_ax = rng.uniform([0.5, 0.3, 0.3], [0.8, 0.45, 0.45])
    specs = [(np.zeros(3), np.eye(3), body_ax, None)]
    for _ in range(k):
        d = _unit(rng.normal(size=3) * np.array([1.0, 1.0, 0.6]))
        joint = d * body_ax * 0.9
        length = rng.uniform(0.35, 0.6)
        ax = np.array([length, rng.uniform(0.08, 0.15), rng.uniform(0.08, 0.15)])
        # limb frame: x axis along d
        t = _unit(np.cross(d, _unit(rng.normal(size=3))))
        rot = np.stack([d, t, np.cross(d, t)], 1)
        specs.append((joint + d * length * 0.9, rot, ax, joint))
    areas = np.array([s[2][0] * s[2][1] + s[2][1] * s[2][2] + s[2][0] * s[2][2] for s in specs])
    counts = np.maximum(1, np.round(n * areas / areas.sum())).astype(int)
    counts[0] += n - counts.sum()
    xs, ids = [], []
    for p, ((c, rot, ax, _), m) in enumerate(zip(specs, counts)):
        xs.append(c + (_sphere(rng, m) * ax) @ rot.T)
        ids.append(np.full(m, p))
    if parts is not None:
        parts.extend(s[3] for s in specs)
    return np.concatenate(xs), np.concatenate(ids)


def make_surface(rng, kind: str, k: int):
    """(points (k, 3), part ids (k,), joints) on a shape of the given kind, radius 1."""
    joints: list = []
    over = 2 * k
    if kind == "superquadric":
        x, pid = superquadric(rng, over)
    elif kind == "blob":
        x, pid = blob(rng, over)
    elif kind == "articulated":
        x, pid = articulated(rng, over, joints)
    else:
        raise ValueError(f"unknown shape kind {kind!r}")
    sel = _fps(x, k, rng)
    x, pid = x[sel], pid[sel]
    c = x.mean(0)
    s = np.linalg.norm(x - c, axis=1).max()
    x = (x - c) / s
    joints = [None if j is None else (j - c) / s for j in joints]
    return x, pid, joints


def deform(rng, x, pid, joints, cfg: DataConfig):
    """Smooth non-rigid deformation D (articulation + RBF fields), before the rigid motion."""
    y = x.copy()
    for p, j in enumerate(joints):
        if j is None:
            continue
        m = pid == p
        rot = _axis_angle(_unit(rng.normal(size=3)), math.radians(cfg.joint_deg) * rng.uniform(-1, 1))
        y[m] = (y[m] - j) @ rot.T + j
    base = y.copy()
    for _ in range(int(rng.integers(cfg.rbf_count[0], cfg.rbf_count[1] + 1))):
        c = base[rng.integers(len(base))]
        w = rng.uniform(*cfg.rbf_width)
        a = rng.normal(size=3)
        a = cfg.rbf_amp * a / np.linalg.norm(a)
        y += a * np.exp(-((base - c) ** 2).sum(1) / (2 * w * w))[:, None]
    return y


def view_crop(x, direction, keep):
    """Ids of the ``keep`` fraction of x furthest along ``direction``."""
    k = int(round(keep * len(x)))
    return np.argsort(-(x @ direction), kind="stable")[:k]


# --------------------------------------------------------------------------- pairs
def make_pair(rng, cfg: DataConfig, want: str = "any", max_tries: int = 200) -> Dict:
    """One pair; ``want`` in {"match", "lomatch", "any"} selects the overlap split."""
    kind = SHAPES[int(rng.integers(len(SHAPES)))]
    x, pid, joints = make_surface(rng, kind, cfg.dense_points)
    y = deform(rng, x, pid, joints, cfg)
    R = _random_rotation(rng, cfg.max_rot_deg)
    t = rng.normal(size=3) * cfg.max_trans
    target = y @ R.T + t                                    # S' = T(D(S)), noiseless
    keep = rng.uniform(*cfg.keep)
    va = _unit(rng.normal(size=3))
    crop_a = view_crop(x, va, keep)
    for _ in range(max_tries):
        # angle between the two view directions, uniform in [0, pi]
        ang = rng.uniform(0, math.pi)
        perp = _unit(np.cross(va, _unit(rng.normal(size=3))))
        vb = math.cos(ang) * va + math.sin(ang) * perp
        crop_b = view_crop(y, vb, keep)
        inter = np.intersect1d(crop_a, crop_b)
        ov = len(inter) / len(crop_a)
        ok = {"match": ov >= HIGH_OVERLAP,
              "lomatch": cfg.min_overlap <= ov < HIGH_OVERLAP,
              "any": ov >= cfg.min_overlap}[want]
        if ok:
            break
    else:
        raise RuntimeError(f"no {want} pair after {max_tries} tries")
    n = cfg.n_points
    if len(crop_a) < n:
        raise ValueError("dense_points * keep must be >= n_points")
    ids_a = rng.choice(crop_a, n, replace=False)
    shared = np.intersect1d(ids_a, inter)                   # A points visible in B
    rest_b = np.setdiff1d(crop_b, inter)
    need = n - len(shared)
    if need <= len(rest_b):
        fill = rng.choice(rest_b, need, replace=False)
    else:  # tiny crops: top up from unused overlap ids
        spare = np.setdiff1d(inter, shared)
        fill = np.concatenate([rest_b, rng.choice(spare, need - len(rest_b), replace=False)])
    ids_b = np.concatenate([shared, fill])
    pa = rng.permutation(n)
    pb = rng.permutation(n)
    ids_a, ids_b = ids_a[pa], ids_b[pb]
    xa = x[ids_a] + rng.normal(size=(n, 3)) * cfg.noise
    xb = target[ids_b] + rng.normal(size=(n, 3)) * cfg.noise
    pos_b = {int(s): j for j, s in enumerate(ids_b)}
    gt = np.array([(i, pos_b[int(s)]) for i, s in enumerate(ids_a) if int(s) in pos_b],
                  dtype=np.int64).reshape(-1, 2)
    return {
        "xa": xa.astype(np.float32), "xb": xb.astype(np.float32),
        "flow_a": target[ids_a].astype(np.float32),          # W_gt(p) for every A point
        "gt": gt, "overlap": float(ov), "kind": kind,
        "split": "match" if ov >= HIGH_OVERLAP else "lomatch",
    }


def _rng(cfg: DataConfig, name: str, i: int, attempt: int = 0):
    tag = {"train": 1, "match": 2, "lomatch": 3}[name]
    # attempt 0 keeps the original seeding, so pairs that never needed a retry are unchanged
    return np.random.default_rng([cfg.seed, tag, i] + ([attempt] if attempt else []))


def make_split(cfg: DataConfig, name: str, count: int, attempts: int = 20) -> List[Dict]:
    want = "any" if name == "train" else name
    out = []
    for i in range(count):
        # some (shape, first view, crop size) draws can never reach the wanted overlap band
        # (e.g. a thin shape whose crops overlap all-or-little): draw a new pair instead
        for attempt in range(attempts):
            try:
                out.append(make_pair(_rng(cfg, name, i, attempt), cfg, want))
                break
            except RuntimeError:
                if attempt == attempts - 1:
                    raise
    return out


def make_dataset(cfg: DataConfig) -> Dict[str, List[Dict]]:
    """{"train": pairs of any overlap >= min_overlap, "match": high-overlap test pairs,
    "lomatch": low-overlap test pairs}."""
    return {"train": make_split(cfg, "train", cfg.n_train),
            "match": make_split(cfg, "match", cfg.n_test),
            "lomatch": make_split(cfg, "lomatch", cfg.n_test)}


def same_cloud_pairs(pairs: List[Dict], seed: int = 0) -> List[Dict]:
    """Noise-robustness set (paper section 4.3): the same cloud on both sides (B = a shuffled
    copy of A, identity deformation), so only the noise added on the source side matters."""
    out = []
    rng = np.random.default_rng([seed, 7])
    for p in pairs:
        n = len(p["xa"])
        perm = rng.permutation(n)
        inv = np.empty(n, dtype=np.int64)
        inv[perm] = np.arange(n)
        xb = p["xa"][perm]
        out.append({"xa": p["xa"], "xb": xb, "flow_a": p["xa"].copy(),
                    "gt": np.stack([np.arange(n), inv], 1), "overlap": 1.0,
                    "kind": p["kind"], "split": "same"})
    return out


def collate(pairs: List[Dict]):
    """Stack equal-size pairs: xa (B,N,3), xb (B,M,3), flow_a (B,N,3) float32 arrays and the
    gt list."""
    return (np.stack([p["xa"] for p in pairs]), np.stack([p["xb"] for p in pairs]),
            np.stack([p["flow_a"] for p in pairs]), [p["gt"] for p in pairs])
