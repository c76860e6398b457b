"""Loop closure: an ORB keyframe database with a bag of binary words, and geometric verification.

Per keyframe (``LoopDetector.add_keyframe``), in order:
1. ORB keypoints and descriptors on static pixels with a depth reading (keyframe.mask True =
   dynamic, dilated so features on a mover's outline are dropped too); each keeps its 3D point.
2. Bag of binary words: a vocabulary tree of k-majority clusters of ORB descriptors, trained
   online on the first keyframes' descriptors [D. Galvez-Lopez and J. D. Tardos, "Bags of binary
   words for fast place recognition in image sequences", IEEE T-RO 28(5), 2012]. TF-IDF weights,
   L1 score s(v, w) = 1 - |v - w|_1 / 2 (their eq. 2), computed through an inverted index, so a
   query touches only the keyframes that share words with it.
3. Candidates: keyframes older than the ``skip_recent`` most recent ones whose score, normalised
   by the score against the previous keyframe (their eq. 3), is above ``min_normalized_score``;
   only the best of neighbouring ids is kept (their "islands").
4. Verification: descriptor matches (Lowe ratio test), 3D-3D RANSAC over Umeyama's closed form
   (dynslam.geometry.umeyama; minimal samples of 3), a minimum inlier count and ratio, then
   refinement with the dense odometry when the pipeline passes ``refine`` (the refined pose must
   stay near the RANSAC pose, and within its uncertainty: chi2 of the change under the RANSAC
   pose's 3D-3D information at most ``refine_max_chi2``).
5. Consistency: a verified loop is accepted only when a loop found from one of the next
   keyframes agrees with it through the odometry (the cycle T_i_j vs T_i_i' T_i'_j' T_j'_j closes
   within ``consistency_translation`` / ``consistency_rotation_deg``); a single lucky match on a
   repeated texture is not enough. The loops still waiting when the sequence ends are decided by
   ``finish`` with a stricter test against the pose graph in place of the second loop.

``query(frame, mask)`` relocalises a frame against every keyframe (no recency skip, no
consistency step). All randomness is seeded from the keyframe ids, so a resumed detector
(``state_dict``/``load_state_dict``) gives the same loops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from dynslam.cache import BoundedCache, SpillStore
from dynslam.config import LoopConfig
from dynslam.errors import DynSlamError
from dynslam.geometry import hat, inverse, make_transform, pose_difference, se3_log
from dynslam.jit import LazyKernel
from dynslam.types import CameraIntrinsics, Keyframe, LoopConstraint, OdometryEstimate, RGBDFrame

STATE_VERSION = 4  # 2: keyframe images apart from their metadata (SpillStore); 3: depth as zlib, not PNG;
                   # 4: images raw (no JPEG / zlib)


class LoopError(DynSlamError):
    """Loop detection was given inconsistent keyframes or state."""


# ---- results -----------------------------------------------------------------------------------

@dataclass
class LoopResult:
    """What one keyframe produced: accepted loops and rejected candidates with the reason.

    rejected: list of ((i, j), reason) with i the candidate (older) and j the new keyframe.
    """

    accepted: list[LoopConstraint] = field(default_factory=list)
    rejected: list[tuple[tuple[int, int], str]] = field(default_factory=list)
    timestamps: dict[int, float] = field(default_factory=dict)
    details: dict[tuple[int, int], dict] = field(default_factory=dict)  # (i, j) -> extra values of accepted loops

    def accepted_dicts(self) -> list[dict]:
        from dynslam.geometry import matrix_to_quat_xyzw

        return [{"keyframe_i": c.i, "keyframe_j": c.j, "timestamp_i": c.timestamp_i, "timestamp_j": c.timestamp_j,
                 "t_i_j": c.T_i_j[:3, 3].tolist(), "q_i_j_xyzw": matrix_to_quat_xyzw(c.T_i_j[:3, :3]).tolist(),
                 "inliers": int(c.inliers), **self.details.get((c.i, c.j), {})} for c in self.accepted]

    def rejected_dicts(self) -> list[dict]:
        return [{"keyframe_i": int(i), "keyframe_j": int(j), "timestamp_i": self.timestamps.get(i, float("nan")),
                 "timestamp_j": self.timestamps.get(j, float("nan")), "reason": reason}
                for (i, j), reason in self.rejected]

    def to_dict(self) -> dict:
        """JSON-serialisable form (what DIR/loops.json holds per keyframe)."""
        return {"accepted": self.accepted_dicts(), "rejected": self.rejected_dicts()}


@dataclass
class Relocalization:
    """Result of ``LoopDetector.query``: the best verified keyframe and the frame's pose in it."""

    keyframe_id: int
    T_kf_cur: np.ndarray
    inliers: int
    score: float

    def to_dict(self) -> dict:
        return {"keyframe_id": self.keyframe_id, "T_kf_cur": self.T_kf_cur.tolist(), "inliers": self.inliers,
                "score": self.score}


@dataclass
class _Features:
    desc: np.ndarray  # (N, 4) uint64: the 256-bit ORB descriptors
    points: np.ndarray  # (N, 3) float64 camera-frame points, metres
    pixels: np.ndarray  # (N, 2) float32


def _points_from_pixels(pixels: np.ndarray, z: np.ndarray, cam: CameraIntrinsics) -> np.ndarray:
    """Back-projection exactly as ``LoopDetector.features`` computes it (float32 pixels, float64 z)."""
    return np.stack([(pixels[:, 0] - cam.cx) / cam.fx * z, (pixels[:, 1] - cam.cy) / cam.fy * z, z], axis=1)


class _StoredFeatures:
    """A keyframe's features as kept in the database: 20 bytes less per keypoint than ``_Features``.

    The 3D points are recomputed from the pixels and their float32 depth (24 -> 4 bytes), bit for
    bit as ``LoopDetector.features`` made them, when a keyframe is verified (a few times per
    keyframe), so results do not change; ``stored`` keeps features it cannot reproduce as they are.
    """

    __slots__ = ("desc", "pixels", "z", "cam")

    def __init__(self, desc: np.ndarray, pixels: np.ndarray, z: np.ndarray, cam: CameraIntrinsics):
        self.desc, self.pixels, self.z, self.cam = desc, pixels, z, cam

    @property
    def points(self) -> np.ndarray:
        return _points_from_pixels(self.pixels, self.z.astype(np.float64), self.cam)

    @staticmethod
    def stored(feats, cam: CameraIntrinsics):
        if isinstance(feats, _StoredFeatures) or feats.points.shape[0] == 0:
            return feats
        z = feats.points[:, 2].astype(np.float32)
        px = np.asarray(feats.pixels)
        if px.dtype != np.float32 or not np.array_equal(
                _points_from_pixels(px, z.astype(np.float64), cam), feats.points):
            return feats  # e.g. synthetic features of a benchmark, not from an image
        return _StoredFeatures(feats.desc, px, z, cam)


# Keyframes rebuilt from the store for refinement (views of the stored bytes; cheap).
_UNPACK_CACHE = 6


@dataclass(frozen=True)
class _PackedKeyframe:
    """What the loop detector keeps of a keyframe for later dense refinement, besides its images.

    The images are kept as they are, without a codec: colour (H, W, 3) uint8 and depth (H, W)
    float32 as raw bytes, the mask bit-packed (~2.2 MB at 640x480, 0.55 MB at 320x240), in a
    ``dynslam.cache.SpillStore`` (in memory up to ``loops.store_memory_mb``, beyond it in a
    temporary file, read back on demand). Until 2026-12-17 they were compressed (colour as JPEG
    quality 95, depth as 16-bit zlib level 1: ~0.2 MB), which cost ~7 ms CPU per 640x480 keyframe
    to pack and ~3 ms per decoded candidate, and the refinement saw JPEG colour; now it aligns the
    very pixels the tracker saw (BENCHMARKS.md, issue 6, pipeline engineer, 2026-12-17).
    """

    id: int
    frame_index: int
    timestamp: float
    T_world_cam: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def pack(cls, kf: Keyframe) -> tuple["_PackedKeyframe", tuple]:
        """(metadata, (rgb bytes, depth float32 bytes, mask bits or None)) of ``kf``."""
        f = kf.frame
        H, W = f.depth.shape
        if f.rgb.shape != (H, W, 3):
            raise LoopError(f"keyframe {kf.id}: colour image of shape {f.rgb.shape}, expected ({H}, {W}, 3) "
                            f"like its depth")
        rgb = np.ascontiguousarray(f.rgb, dtype=np.uint8).tobytes()
        depth = np.ascontiguousarray(f.depth, dtype=np.float32).tobytes()
        bits = None if kf.mask is None else np.packbits(np.asarray(kf.mask, dtype=bool)).tobytes()
        meta = cls(int(kf.id), int(kf.frame_index), float(kf.timestamp), np.array(kf.T_world_cam, dtype=np.float64),
                   (int(H), int(W)))
        return meta, (rgb, depth, bits)

    def unpack(self, images: tuple) -> Keyframe:
        """The keyframe again: its colour and depth are read-only views of the stored bytes."""
        rgb_b, depth_b, mask_bits = images
        H, W = self.shape
        rgb = np.frombuffer(rgb_b, np.uint8).reshape(H, W, 3)
        depth = np.frombuffer(depth_b, np.float32).reshape(H, W)
        mask = None
        if mask_bits is not None:
            mask = np.unpackbits(np.frombuffer(mask_bits, np.uint8), count=H * W).reshape(H, W).view(bool)
        frame = RGBDFrame(self.frame_index, self.timestamp, rgb, depth)
        return Keyframe(self.id, self.frame_index, self.timestamp, frame, self.T_world_cam.copy(), mask)


# ---- binary descriptors ------------------------------------------------------------------------

def _nearest(a8: np.ndarray, b8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``a8`` ((N, 32) uint8 descriptors) the index of its nearest row of ``b8``
    and the Hamming distance: cv2.batchDistance, the lowest index on ties as np.argmin of a
    popcount distance matrix gives (3x faster than numpy's bitwise_count at N = 5000, k = 8)."""
    dist, nn = cv2.batchDistance(a8, b8, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
    return nn[:, 0], dist[:, 0]


class Vocabulary:
    """Vocabulary tree of binary words (k-majority clustering at every node, Galvez-Lopez 2012)."""

    def __init__(self, centers: np.ndarray, children: np.ndarray, words: np.ndarray, idf: np.ndarray):
        self.centers = centers  # (nodes, 4) uint64
        self.children = children  # (nodes, k) int32, -1 = none
        self.words = words  # (nodes,) int32 word id of a leaf, -1 for inner nodes
        self.idf = idf  # (n_words,) float64

    @property
    def size(self) -> int:
        return int(self.idf.shape[0])

    @classmethod
    def train(cls, descriptors: list[np.ndarray], branching: int, depth: int, iterations: int,
              rng: np.random.Generator) -> "Vocabulary":
        """Train on the descriptors of some keyframes (list of (N_k, 4) arrays, one per keyframe)."""
        data = np.ascontiguousarray(np.concatenate(descriptors))
        data8 = data.view(np.uint8)  # (N, 32) for cv2's Hamming kernel
        bits = np.unpackbits(data8, axis=1).astype(np.float32)  # (N, 256): the majority votes
        centers = [np.zeros(4, np.uint64)]
        children = [[-1] * branching]
        todo = [(0, np.arange(data.shape[0]), 0)]
        while todo:
            node, idx, level = todo.pop(0)
            if level >= depth or idx.shape[0] <= branching:
                continue
            sub, sub8 = data[idx], data8[idx]
            # k-means++ seeding in Hamming space, then Lloyd iterations with majority centres.
            seeds = [int(rng.integers(sub.shape[0]))]
            dmin = _nearest(sub8, sub8[seeds])[1].astype(np.float64)
            for _ in range(1, branching):
                p = dmin**2
                if p.sum() <= 0:
                    break
                # rng.choice(n, p=p / p.sum()) without its argument checks (~30 us a call, a few
                # thousand calls): the same single uniform draw and cdf search, the same index.
                cdf = np.cumsum(p / p.sum())
                cdf /= cdf[-1]
                seeds.append(int(np.searchsorted(cdf, rng.random(), side="right")))
                dmin = np.minimum(dmin, _nearest(sub8, sub8[seeds[-1:]])[1])
            cent = sub[seeds].copy()
            sub_bits = bits[idx]
            assign = None
            for _ in range(iterations):
                new_assign = _nearest(sub8, cent.view(np.uint8))[0]
                if assign is not None and np.array_equal(new_assign, assign):
                    break
                assign = new_assign
                # The k-majority centres (each bit set where most members have it, ties -> 0),
                # every cluster's votes at once: a one-hot product, exact in float32 (integer sums
                # below 2^24).
                size = np.bincount(assign, minlength=cent.shape[0])
                onehot = np.zeros((cent.shape[0], sub.shape[0]), np.float32)
                onehot[assign, np.arange(sub.shape[0])] = 1.0
                votes = onehot @ sub_bits
                for c in np.flatnonzero(size):
                    cent[c] = np.packbits(votes[c] * 2 > size[c]).view(np.uint64)
            for c in range(cent.shape[0]):
                member_idx = idx[assign == c]
                if member_idx.shape[0] == 0:
                    continue
                child = len(centers)
                centers.append(cent[c])
                children.append([-1] * branching)
                children[node][c] = child
                todo.append((child, member_idx, level + 1))
        centers_a = np.array(centers, dtype=np.uint64)
        children_a = np.array(children, dtype=np.int32)
        is_leaf = (children_a < 0).all(axis=1)
        is_leaf[0] = False if (children_a[0] >= 0).any() else True
        words = np.full(len(centers), -1, np.int32)
        words[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
        vocab = cls(centers_a, children_a, words, np.zeros(int(is_leaf.sum())))
        # IDF from the training keyframes (Galvez-Lopez 2012, section IV-A).
        docs = np.zeros(vocab.size)
        for d in descriptors:
            docs[np.unique(vocab.transform(d))] += 1
        vocab.idf = np.log(len(descriptors) / np.maximum(docs, 1.0)) + 1e-3
        return vocab

    def transform(self, desc: np.ndarray) -> np.ndarray:
        """Word id of each (N, 4) descriptor: descend the tree to the nearest child each level
        (the lowest child index on equal distances), in one compiled loop (``_TRANSFORM``;
        ~0.05 instead of ~2.6 ms for 1,000 descriptors in numpy, same words)."""
        desc = np.ascontiguousarray(desc, dtype=np.uint64)
        if desc.ndim != 2 or desc.shape[1] != 4:
            raise LoopError(f"descriptors of shape {desc.shape}, expected (N, 4) uint64 (256-bit ORB)")
        return _TRANSFORM(desc, self.centers, self.children, self.words)

    def transform_numpy(self, desc: np.ndarray) -> np.ndarray:
        """``transform`` in numpy, level by level (the reference the compiled one is tested against)."""
        node = np.zeros(desc.shape[0], np.int64)
        while True:
            ch = self.children[node]  # (N, k)
            active = (ch >= 0).any(axis=1)
            if not active.any():
                break
            a = np.nonzero(active)[0]
            cha = ch[a]
            d = np.bitwise_count(self.centers[np.maximum(cha, 0)] ^ desc[a, None, :]).sum(axis=-1, dtype=np.int32)
            d[cha < 0] = 1 << 20
            node[a] = cha[np.arange(a.shape[0]), np.argmin(d, axis=1)]
        return self.words[node]

    def bow(self, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """L1-normalised TF-IDF vector as (word ids sorted, weights)."""
        if desc.shape[0] == 0:
            return np.zeros(0, np.int32), np.zeros(0)
        words, counts = np.unique(self.transform(desc), return_counts=True)
        w = counts / desc.shape[0] * self.idf[words]
        return words.astype(np.int32), w / max(w.sum(), 1e-300)

    def state(self) -> dict:
        return {"centers": self.centers, "children": self.children, "words": self.words, "idf": self.idf}


def _transform_words(desc, centers, children, words):
    """Vocabulary.transform's descent, one descriptor at a time (compiled as ``_TRANSFORM``).

    Hamming distance by a 64-bit popcount (the SWAR bit count, Hacker's Delight 5-2); a child
    wins only when strictly nearer, so ties go to the lowest child index as np.argmin gives.
    """
    m1, m2, m4 = np.uint64(0x5555555555555555), np.uint64(0x3333333333333333), np.uint64(0x0F0F0F0F0F0F0F0F)
    h01, s1, s2, s4, s56 = np.uint64(0x0101010101010101), np.uint64(1), np.uint64(2), np.uint64(4), np.uint64(56)
    n, k = desc.shape[0], children.shape[1]
    out = np.empty(n, np.int32)
    for i in range(n):
        node = 0
        while True:
            best, best_d = -1, 1 << 20
            for c in range(k):
                ch = children[node, c]
                if ch < 0:
                    continue
                d = 0
                for b in range(4):
                    x = centers[ch, b] ^ desc[i, b]
                    x = x - ((x >> s1) & m1)
                    x = (x & m2) + ((x >> s2) & m2)
                    x = (x + (x >> s4)) & m4
                    d += int((x * h01) >> s56)
                if d < best_d:
                    best, best_d = ch, d
            if best < 0:
                break
            node = best
        out[i] = words[node]
    return out


_TRANSFORM = LazyKernel(_transform_words)


class InvertedIndex:
    """word -> (keyframe rows, weights), all words in one flat buffer.

    Word w's postings fill the slots start[w] .. start[w] + n[w] (in insertion order) of a
    region of cap[w] slots. Adding a keyframe and scoring a query are then a few array
    operations over its words, not a python loop per word (at 1,000 keyframes the per-word
    loops were ~1/3 of the loop query's CPU). When a word's region is full, the layout is
    rebuilt with room for every word to double (at least ``min_slots``): rebuilds get rarer as
    the index grows, each costs one pass over the postings.
    """

    min_slots = 16

    def __init__(self, n_words: int):
        self._n = np.zeros(n_words, np.int64)
        self._cap = np.zeros(n_words, np.int64)
        self._start = np.zeros(n_words, np.int64)
        self._ids = np.zeros(0, np.int32)
        self._w = np.zeros(0)
        self.rebuilds = 0

    def add(self, kf: int, words: np.ndarray, weights: np.ndarray) -> None:
        """Postings of keyframe row ``kf``: ``words`` (unique, as Vocabulary.bow gives them), ``weights``."""
        words = np.asarray(words, np.int64)
        if words.shape[0] == 0:
            return
        if np.unique(words).shape[0] != words.shape[0]:
            raise LoopError(f"keyframe {kf}: a word appears twice in its bag of words")
        if np.any(self._n[words] >= self._cap[words]):
            self._rebuild()
        pos = self._start[words] + self._n[words]
        self._ids[pos] = kf
        self._w[pos] = weights
        self._n[words] += 1

    def _rebuild(self) -> None:
        n = self._n
        cap = np.maximum(2 * n, self.min_slots)
        start = np.cumsum(cap) - cap
        ids = np.zeros(int(cap.sum()), np.int32)
        w = np.zeros(ids.shape[0])
        src, dst = self._slots(self._start, n), self._slots(start, n)
        ids[dst] = self._ids[src]
        w[dst] = self._w[src]
        self._start, self._cap, self._ids, self._w = start, cap, ids, w
        self.rebuilds += 1

    @staticmethod
    def _slots(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """Concatenated ranges starts[k] .. starts[k] + lengths[k], in order."""
        total = int(lengths.sum())
        return np.repeat(starts - (np.cumsum(lengths) - lengths), lengths) + np.arange(total)

    def scores(self, words: np.ndarray, weights: np.ndarray, n_keyframes: int) -> np.ndarray:
        """(n_keyframes,) L1 score of the query against every keyframe; only shared words are visited.

        For L1-normalised non-negative vectors 1 - |v - w|_1 / 2 = sum over shared words of min(v, w).
        """
        if words.shape[0] == 0:
            return np.zeros(n_keyframes)
        words = np.asarray(words, np.int64)
        lengths = self._n[words]
        keep = lengths > 0
        if not keep.any():
            return np.zeros(n_keyframes)
        lengths = lengths[keep]
        slots = self._slots(self._start[words[keep]], lengths)
        q = np.repeat(weights[keep], lengths)
        return np.bincount(self._ids[slots], weights=np.minimum(q, self._w[slots]), minlength=n_keyframes)


# ---- geometry ----------------------------------------------------------------------------------

def _umeyama_batch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid dst ~ R src + t for a batch (M, n, 3) of point sets (Umeyama 1991, eqs. 34-41)."""
    ms, md = src.mean(axis=1, keepdims=True), dst.mean(axis=1, keepdims=True)
    cov = np.einsum("mni,mnj->mij", dst - md, src - ms)  # eq. 38 (unscaled)
    U, _, Vt = np.linalg.svd(cov)
    S = np.tile(np.eye(3), (src.shape[0], 1, 1))
    S[:, 2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))  # eq. 39
    S[S[:, 2, 2] == 0, 2, 2] = 1.0
    R = U @ S @ Vt  # eq. 40
    t = md[:, 0, :] - np.einsum("mij,mj->mi", R, ms[:, 0, :])  # eq. 41
    T = np.tile(np.eye(4), (src.shape[0], 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


def ransac_rigid(src: np.ndarray, dst: np.ndarray, threshold: float, iterations: int,
                 rng: np.random.Generator, confidence: float = 0.999) -> tuple[np.ndarray, np.ndarray]:
    """3D-3D RANSAC: T with dst ~ T src, and the inlier mask (residual < threshold metres).

    Hypotheses from random minimal samples of 3 are scored in one batch; the best is refitted on
    its inliers (Umeyama) and the inliers recounted. The number of hypotheses adapts to the
    inlier ratio seen so far (the standard bound log(1 - confidence) / log(1 - w^3)).
    """
    from dynslam.geometry import umeyama

    n = src.shape[0]
    if n < 3:
        return np.eye(4), np.zeros(n, bool)
    best_T, best_in = np.eye(4), np.zeros(n, bool)
    done, batch = 0, 64
    needed = iterations
    while done < min(needed, iterations):
        m = min(batch, iterations - done)
        idx = rng.integers(0, n, size=(m, 3))
        idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]
        if idx.shape[0] == 0:
            done += m
            continue
        Ts = _umeyama_batch(src[idx], dst[idx])
        pred = np.matmul(src[None], Ts[:, :3, :3].transpose(0, 2, 1)) + Ts[:, None, :3, 3]
        inl = np.sum((pred - dst[None]) ** 2, axis=2) < threshold * threshold
        counts = inl.sum(axis=1)
        k = int(np.argmax(counts))
        if counts[k] > best_in.sum():
            best_T, best_in = Ts[k], inl[k]
            w = best_in.sum() / n
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - w**3, 1e-12)))) if w < 1 else 0
        done += m
    for _ in range(2):
        if best_in.sum() < 3:
            break
        R, t, _ = umeyama(src[best_in], dst[best_in])
        T = make_transform(R, t)
        inl = np.linalg.norm(src @ R.T + t - dst, axis=1) < threshold
        if inl.sum() < best_in.sum():
            break
        best_T, best_in = T, inl
    return best_T, best_in


def point_information(points_j: np.ndarray, T_i_j: np.ndarray, sigma: float) -> np.ndarray:
    """6x6 information (rotation first, right perturbation) of T_i_j from 3D-3D inliers.

    Residual r = T_i_j exp(xi) p - q; with T exp(xi) p ~ T p + R (w x p + v) the Jacobian is
    R [-hat(p), I], so H = sum J^T J / sigma^2 (point noise isotropic with sigma metres).
    """
    # J^T J = [[hat(p)^T hat(p), hat(p)], [-hat(p), I]] since R^T R = I, and
    # hat(p)^T hat(p) = |p|^2 I - p p^T: sums over the points suffice (R drops out).
    p = np.asarray(points_j, dtype=np.float64).reshape(-1, 3)
    S = p.sum(axis=0)
    H = np.zeros((6, 6))
    H[:3, :3] = np.sum(p * p) * np.eye(3) - p.T @ p
    H[:3, 3:] = hat(S)
    H[3:, :3] = -hat(S)
    H[3:, 3:] = p.shape[0] * np.eye(3)
    return H / sigma**2


def changed_pixels(depth_i: np.ndarray, depth_j: np.ndarray, T_i_j: np.ndarray, cam: CameraIntrinsics,
                   tolerance: float, relative: float, mask_j: np.ndarray | None = None) -> np.ndarray:
    """Pixels of view i that show something in front of the surface view j sees there.

    View j's depth (its static pixels: ``mask_j`` False) is warped into view i with T_i_j (a
    z-buffer keeps the nearest point per pixel); a pixel of i whose own depth is nearer than the
    warped one by more than ``tolerance + relative * depth`` sees an object that was not there
    when j was taken, through which j saw the scene behind: a mover that left. Between the two
    ends of a loop, seconds or minutes apart, this finds the movers a keyframe's mask missed
    (keyframe 0's mask has no earlier view to be made from). Occlusion edges of the static scene
    flag a few pixels too; those are only static pixels left out of the alignment.

    Above ~80,000 pixels the test runs on a grid of every s-th row and column (s = 2 at
    640x480) and the result is scaled back up: the z-buffer's scatter-min is the cost (~50 ms
    CPU for all 307,200 pixels, ~12 ms on the grid).
    """
    H, W = depth_i.shape
    s = max(1, int(round(np.sqrt(H * W / 80000.0))))
    dj = depth_j[::s, ::s]
    ok = dj > 0
    if mask_j is not None:
        ok &= ~np.asarray(mask_j, dtype=bool)[::s, ::s]
    h, w = dj.shape
    v, u = np.nonzero(ok)
    if u.size == 0:
        return np.zeros((H, W), bool)
    z = dj[v, u].astype(np.float64)
    u, v = u * s, v * s  # full-resolution pixel of each grid point
    Y = T_i_j[:3, :3] @ cam.backproject(u, v, z) + T_i_j[:3, 3:4]
    Y = Y[:, Y[2] > 1e-6]
    ui, vi = cam.project(Y)
    ui, vi = np.rint(ui / s).astype(np.int64), np.rint(vi / s).astype(np.int64)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    warped = np.full(h * w, np.inf)
    np.minimum.at(warped, vi[inside] * w + ui[inside], Y[2, inside])
    warped = warped.reshape(h, w)
    d = depth_i[::s, ::s].astype(np.float64)
    seen = np.isfinite(warped)
    out = np.zeros((h, w), bool)
    out[seen] = (d[seen] > 0) & (d[seen] < warped[seen] - (tolerance + relative * warped[seen]))
    if s > 1:
        out = np.repeat(np.repeat(out, s, axis=0), s, axis=1)[:H, :W]
    return out


# ---- the detector ------------------------------------------------------------------------------

class LoopDetector:
    """ORB keyframe database with bag-of-words retrieval and depth-based verification."""

    def __init__(self, cfg: LoopConfig | None = None, intrinsics: CameraIntrinsics | None = None):
        if intrinsics is None:
            raise LoopError("LoopDetector needs the camera intrinsics")
        self.cfg = cfg if cfg is not None else LoopConfig()
        self.cam = intrinsics
        self._orb = cv2.ORB_create(nfeatures=self.cfg.orb_features, scaleFactor=1.2, nlevels=8,
                                   fastThreshold=self.cfg.fast_threshold)
        self._reset()

    def _reset(self) -> None:
        self.vocabulary: Vocabulary | None = None
        self._index: InvertedIndex | None = None
        self._ids: list[int] = []  # keyframe ids in insertion order (row of each in the index)
        self._row: dict[int, int] = {}
        self._features: dict[int, _Features] = {}
        self._bows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._poses: dict[int, np.ndarray] = {}
        self._times: dict[int, float] = {}
        self._path: dict[int, float] = {}  # distance travelled from the first keyframe (m), as estimated
        # The same poses and paths by row (insertion order), for the proximity candidates.
        self._pose_rows = np.zeros((0, 4, 4))
        self._path_rows = np.zeros(0)
        self._keyframes: dict[int, _PackedKeyframe] = {}  # for dense refinement; images in self._images
        if getattr(self, "_images", None) is not None:
            self._images.close()
        self._images = SpillStore(self.cfg.store_memory_mb * 1024 * 1024, prefix="dynslam_loops_")
        self._unpack_cache = BoundedCache(_UNPACK_CACHE)  # a few rebuilt ones (see _unpacked)
        self._adding: Keyframe | None = None  # the keyframe add_features is working on
        self._hypotheses: list[dict] = []  # verified, not yet confirmed loops of recent keyframes
        self._accepted: set[tuple[int, int]] = set()
        self._closed: list[tuple[int, int]] = []  # accepted loops recent enough to mark a closed place
        self.last_timing: dict = {}
        self._last_refine_chi2: float | None = None  # of the last _verify (None: not refined)
        self.bow_ms = 0.0
        self.bow_cpu_ms = 0.0

    def __len__(self) -> int:
        return len(self._ids)

    # ---- features ------------------------------------------------------------------------------

    def features(self, frame: RGBDFrame, mask: np.ndarray | None) -> _Features:
        """ORB on static pixels with depth; keeps each keypoint's 3D point (camera frame)."""
        gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        allowed = frame.depth > 0
        if mask is not None:
            if mask.shape != frame.depth.shape:
                raise LoopError(f"frame {frame.index}: mask shape {mask.shape} differs from the image "
                                f"{frame.depth.shape}")
            dynamic = mask.astype(np.uint8)
            if self.cfg.mask_dilate_px > 0:
                k = 2 * self.cfg.mask_dilate_px + 1
                dynamic = cv2.dilate(dynamic, np.ones((k, k), np.uint8))
            allowed &= dynamic == 0
        kps, desc = self._orb.detectAndCompute(gray, allowed.astype(np.uint8) * 255)
        if desc is None or not kps:
            return _Features(np.zeros((0, 4), np.uint64), np.zeros((0, 3)), np.zeros((0, 2), np.float32))
        px = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32, copy=False)  # = [k.pt for k in kps]
        u = np.clip(np.rint(px[:, 0]).astype(int), 0, frame.depth.shape[1] - 1)
        v = np.clip(np.rint(px[:, 1]).astype(int), 0, frame.depth.shape[0] - 1)
        z = frame.depth[v, u].astype(np.float64)
        ok = z > 0
        c = self.cam
        pts = _points_from_pixels(px, z, c)
        desc = np.ascontiguousarray(desc[ok]).view(np.uint64)
        return _Features(desc, pts[ok], px[ok])

    # ---- database ------------------------------------------------------------------------------

    def _train_if_ready(self) -> None:
        if self.vocabulary is not None or len(self._ids) < self.cfg.vocabulary_keyframes:
            return
        rng = np.random.default_rng(self.cfg.seed)
        descs = [self._features[k].desc for k in self._ids if self._features[k].desc.shape[0]]
        if not descs:
            return
        self.vocabulary = Vocabulary.train(descs, self.cfg.vocabulary_branching, self.cfg.vocabulary_depth,
                                           self.cfg.vocabulary_iterations, rng)
        self._index = InvertedIndex(self.vocabulary.size)
        for k in self._ids:
            self._index_keyframe(k)

    def _put_row(self, k: int) -> None:
        """Keyframe k's pose and path into the row arrays (grown by doubling)."""
        r = self._row[k]
        if r >= self._pose_rows.shape[0]:
            cap = max(64, 2 * r)
            poses, path = np.zeros((cap, 4, 4)), np.zeros(cap)
            poses[:r], path[:r] = self._pose_rows[:r], self._path_rows[:r]
            self._pose_rows, self._path_rows = poses, path
        self._pose_rows[r] = self._poses[k]
        self._path_rows[r] = self._path[k]

    def _index_keyframe(self, k: int) -> None:
        words, weights = self.vocabulary.bow(self._features[k].desc)
        self._bows[k] = (words, weights)
        self._index.add(self._row[k], words, weights)

    def _scores(self, words, weights) -> np.ndarray:
        return self._index.scores(words, weights, len(self._ids))

    def _unpacked(self, kid: int) -> Keyframe:
        """The stored keyframe, from a small cache: the new keyframe is compared with several
        candidates, and on a revisit the same old keyframes come up again and again. The keyframe
        being added is the caller's own object (the same images and mask as the stored ones), so
        the refinement may use what was already prepared for it (see ``add_features``)."""
        if self._adding is not None and self._adding.id == kid:
            return self._adding
        return self._unpack_cache.get(kid, lambda: self._keyframes[kid].unpack(self._images.get(kid)))

    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Refresh the stored keyframe poses (e.g. with the back end's optimised ones)."""
        for k, T in poses.items():
            if k in self._poses:
                self._poses[k] = np.asarray(T, dtype=np.float64).copy()
                self._pose_rows[self._row[k]] = self._poses[k]

    # ---- per keyframe --------------------------------------------------------------------------

    def add_keyframe(self, keyframe: Keyframe, refine=None) -> LoopResult:
        """Store ``keyframe`` and look for loops to older keyframes.

        refine: optional ``refine(kf_i, kf_j, T_i_j_init) -> OdometryEstimate`` (dense alignment of
        keyframe j to keyframe i, T_ref_cur = T_i_j). Returns accepted loops (usually confirmed by
        this keyframe, so they may end at an earlier one) and rejected candidates with reasons.
        """
        if int(keyframe.id) in self._row:
            raise LoopError(f"keyframe {keyframe.id} was already added to the loop detector")
        feats = self.features(keyframe.frame, keyframe.mask)
        return self.add_features(int(keyframe.id), feats, keyframe.T_world_cam, keyframe.timestamp, keyframe,
                                 refine)

    def add_features(self, kid: int, feats: _Features, T_world_cam: np.ndarray, timestamp: float,
                     keyframe: Keyframe | None = None, refine=None) -> LoopResult:
        """``add_keyframe`` after feature extraction (benchmarks feed synthetic features here)."""
        if kid in self._row:
            raise LoopError(f"keyframe {kid} was already added to the loop detector")
        result = LoopResult()
        self._row[kid] = len(self._ids)
        self._ids.append(kid)
        self._features[kid] = _StoredFeatures.stored(feats, self.cam)
        self._poses[kid] = np.asarray(T_world_cam, dtype=np.float64).copy()
        self._times[kid] = float(timestamp)
        prev = self._ids[-2] if len(self._ids) > 1 else None
        self._path[kid] = 0.0 if prev is None else self._path[prev] + float(
            np.linalg.norm(self._poses[kid][:3, 3] - self._poses[prev][:3, 3]))
        self._put_row(kid)
        if keyframe is not None:
            self._keyframes[kid], images = _PackedKeyframe.pack(keyframe)
            self._images.put(kid, images)
        result.timestamps = self._times
        self._adding = keyframe if keyframe is not None and int(keyframe.id) == kid else None
        try:
            return self._search(kid, refine, result)
        finally:
            self._adding = None

    def _search(self, kid: int, refine, result: LoopResult) -> LoopResult:
        """Steps 2-5 of the module docstring for the keyframe just stored as ``kid``."""
        if not self.cfg.enabled:
            return result
        if self.vocabulary is None:
            self._train_if_ready()
            return result
        t_bow, c_bow = time.perf_counter(), time.process_time()
        self._index_keyframe(kid)
        self.bow_ms = (time.perf_counter() - t_bow) * 1e3
        self.bow_cpu_ms = (time.process_time() - c_bow) * 1e3
        # Hypotheses older than the consistency window can no longer be confirmed.
        self._hypotheses = [h for h in self._hypotheses
                            if self._row[kid] - self._row[h["j"]] <= self.cfg.consistency_window]
        self._closed = [(i, j) for i, j in self._closed
                        if self._row[kid] - self._row[j] <= self.cfg.closed_place_keyframes]
        verified = []
        t0, c0 = time.perf_counter(), time.process_time()
        candidates = self._candidates(kid)
        t1, c1 = time.perf_counter(), time.process_time()
        tried = 0
        # Best first (word score, then pose proximity); stop once max_verified loops passed: a
        # keyframe gains little from a second loop to the same revisit, and each verification
        # (matching, RANSAC, dense refinement) is the detector's main cost.
        for i, score in candidates:
            if len(verified) >= self.cfg.max_verified:
                break
            closed = self._closed_by(i, kid)
            if closed is not None:
                result.rejected.append(((i, kid), f"place already closed by loop {closed[0]}-{closed[1]}"))
                continue
            tried += 1
            loop, reason = self._verify(i, kid, refine)
            if loop is None:
                result.rejected.append(((i, kid), reason))
            else:
                verified.append((loop, self._last_refine_chi2))
        self.last_timing = {"retrieval_ms": (t1 - t0) * 1e3, "verification_ms": (time.perf_counter() - t1) * 1e3,
                            "retrieval_cpu_ms": (c1 - c0) * 1e3,
                            "verification_cpu_ms": (time.process_time() - c1) * 1e3, "candidates": len(candidates),
                            "verified_candidates": tried}
        new_hyp = []
        for loop, chi2 in verified:
            h = {"i": loop.i, "j": loop.j, "T": loop.T_i_j, "loop": loop, "confirmed": False, "refine_chi2": chi2}
            if self.cfg.consistency_window == 0:
                self._accept(h, result)
                continue
            for old in self._hypotheses:
                if self._consistent(old, h):
                    self._accept(old, result)
                    self._accept(h, result)
            if not h["confirmed"]:
                new_hyp.append(h)
        self._hypotheses.extend(new_hyp)
        return result

    def finish(self, predict=None) -> LoopResult:
        """Decide the loops still waiting for confirmation when the sequence ends.

        A verified loop is accepted when a loop from one of the next ``consistency_window``
        keyframes agrees with it; one found from the last keyframes can no longer get that. Where
        a lap is closed only there (synth room --loop seed 0: keyframe 97 of 98 sees keyframe 0,
        keyframe 96 did with 25 RANSAC inliers < 30), the run then ended without its loop. Each such
        lone loop has passed RANSAC, the drift budget and the dense refinement with its chi2 test
        (``_verify``); in place of the second loop it must pass a stricter test:
        - at least ``final_min_inliers`` RANSAC inliers, and the dense refinement must have run;
        - ``predict(loop)``, the squared Mahalanobis distance of the loop from the pose graph's
          estimate with the graph's covariance of the relative pose plus the loop's
          (``PoseGraph.loop_prediction_chi2``), at most ``final_max_chi2``: the odometry and
          local constraints of the whole run must find the loop plausible;
        - no other lone loop left at the end (they disagree, or they would have confirmed each
          other): conflicting evidence rejects both.
        Called once, after the last keyframe; nothing is left waiting afterwards.
        """
        result = LoopResult()
        result.timestamps = self._times
        pending = [h for h in self._hypotheses if not h["confirmed"] and (h["i"], h["j"]) not in self._accepted]
        self._hypotheses = []
        if not self.cfg.enabled or not self.cfg.final_loops:
            return result
        cfg = self.cfg
        for h in pending:
            key = (h["i"], h["j"])
            others = [o for o in pending if o is not h and o["j"] != h["j"] and not self._consistent(o, h)]
            loop = h["loop"]
            if others:
                o = others[0]
                why = f"end of run: lone loop, disagrees with the lone loop {o['i']}-{o['j']}"
            elif h.get("refine_chi2") is None:
                why = "end of run: lone loop without dense refinement"
            elif loop.inliers < cfg.final_min_inliers:
                why = f"end of run: lone loop, {loop.inliers} RANSAC inliers < {cfg.final_min_inliers}"
            elif predict is None:
                why = "end of run: lone loop, no pose graph to check it against"
            else:
                chi2 = float(predict(loop))
                h["graph_chi2"] = chi2
                why = "" if chi2 <= cfg.final_max_chi2 else (
                    f"end of run: lone loop, chi2 {chi2:.1f} from the pose graph's prediction > {cfg.final_max_chi2:g}")
            if why:
                result.rejected.append((key, why))
                continue
            self._accept(h, result)
            result.details.setdefault(key, {}).update({"end_of_run": True, "graph_chi2": h["graph_chi2"]})
        return result

    def _accept(self, h: dict, result: LoopResult) -> None:
        h["confirmed"] = True
        key = (h["i"], h["j"])
        if key in self._accepted:
            return
        self._accepted.add(key)
        self._closed.append(key)
        result.accepted.append(h["loop"])
        if h.get("refine_chi2") is not None:
            result.details[key] = {"refine_chi2": float(h["refine_chi2"])}

    def _closed_by(self, i: int, j: int) -> tuple[int, int] | None:
        """A recently accepted loop (i', j') that already closes the place of candidate i, or None.

        Within ``closed_place_keyframes`` keyframes after j', keyframe j is close to j' and the
        candidates near i' (as far as the camera can have moved since, plus an island) lie in the
        same overlap; a further loop there adds almost no information to the pose graph (it
        repeats the cycle the accepted pair closed) but costs a full verification. ORB-SLAM
        likewise waits a number of keyframes after a loop correction [Mur-Artal and Tardos,
        "ORB-SLAM2", IEEE T-RO 33(5), 2017]; here only the closed place is skipped, not other ones.
        """
        W = self.cfg.closed_place_keyframes
        if W <= 0:
            return None
        for ci, cj in self._closed:
            if 0 < self._row[j] - self._row[cj] <= W and abs(self._row[i] - self._row[ci]) <= W + self.cfg.island_size:
                return ci, cj
        return None

    def _consistent(self, a: dict, b: dict) -> bool:
        """Cycle check of two loops (i, j) and (i', j') through the stored keyframe poses.

        The relative poses T_i_i' and T_j_j' between keyframes close in time are accurate even
        when the world poses have drifted, so T_i_j must equal T_i_i' T_i'_j' T_j'_j.
        """
        if b["j"] == a["j"]:
            return False
        P = self._poses
        T_i_ip = inverse(P[a["i"]]) @ P[b["i"]]
        T_jp_j = inverse(P[b["j"]]) @ P[a["j"]]
        pred = T_i_ip @ b["T"] @ T_jp_j
        dt, dr = pose_difference(a["T"], pred)
        return dt <= self.cfg.consistency_translation and dr <= self.cfg.consistency_rotation_deg

    def _candidates(self, kid: int) -> list[tuple[int, float]]:
        """Older keyframes (outside the recent window) whose normalised score is high enough."""
        cfg = self.cfg
        words, weights = self._bows[kid]
        scores = self._scores(words, weights)
        row = self._row[kid]
        if row == 0:
            return []
        # DBoW2's normaliser: the score against the previous keyframe, which sees the same place.
        prev = scores[row - 1]
        if prev <= 0:
            return []
        limit = row - cfg.skip_recent
        if limit <= 0:
            return []
        s = scores[:limit] / prev
        order = np.argsort(-s, kind="stable")
        out: list[tuple[int, float]] = []
        for r in order:
            if s[r] < cfg.min_normalized_score or len(out) >= cfg.candidates:
                break
            if any(abs(int(r) - self._row[c]) <= cfg.island_size for c, _ in out):
                continue  # same place as a better candidate
            out.append((self._ids[int(r)], float(s[r])))
        return out + self._proximity_candidates(kid, limit, {c for c, _ in out})

    def _proximity_candidates(self, kid: int, limit: int, taken: set) -> list[tuple[int, float]]:
        """Older keyframes nearest the current pose estimate that the drift budget allows.

        Where a texture makes bag-of-words scores flat (every view has the same words), the
        pose estimate still says where to look; the drift check bounds how far.
        """
        cfg = self.cfg
        if cfg.proximity_candidates <= 0 or limit <= 0:
            return []
        ids = self._ids[:limit]
        P = self._pose_rows[:limit]
        T = self._poses[kid]
        dist = np.linalg.norm(P[:, :3, 3] - T[:3, 3], axis=1)
        path = np.abs(self._path[kid] - self._path_rows[:limit])
        cos = P[:, :3, 2] @ T[:3, 2]
        ok = (dist <= cfg.max_drift_ratio * path + cfg.max_drift_offset) & (
            cos >= np.cos(np.radians(cfg.proximity_max_angle_deg)))
        # Rank by how far the seen scene moves between the two views, not by camera distance
        # alone: turning by an angle a moves the points at the keyframe's median feature depth z
        # by about z * a, which for a room at 1-3 m weighs as much as the translation (a camera
        # 3 cm nearer but turned 4 deg further away sees less of the same scene).
        pts = self._features[kid].points
        depth = float(np.median(pts[:, 2])) if pts.shape[0] else 0.0
        rank = dist + depth * np.arccos(np.clip(cos, -1.0, 1.0))
        out: list[tuple[int, float]] = []
        order = np.argsort(rank, kind="stable")
        for r in order[ok[order]].tolist():
            if len(out) >= cfg.proximity_candidates:
                break
            k = ids[r]
            if k in taken or any(abs(self._row[k] - self._row[c]) <= cfg.island_size for c in taken):
                continue
            out.append((k, 0.0))
            taken = taken | {k}
        return out

    def _verify(self, i: int, j: int, refine, feats_j: _Features | None = None):
        """Geometric verification of keyframe j (or a query frame) against keyframe i.

        Returns (LoopConstraint, '') or (None, reason).
        """
        cfg = self.cfg
        self._last_refine_chi2 = None
        fi = self._features[i]
        fj = self._features[j] if feats_j is None else feats_j
        if fi.desc.shape[0] < cfg.min_inliers or fj.desc.shape[0] < cfg.min_inliers:
            return None, f"too few features ({fi.desc.shape[0]}, {fj.desc.shape[0]})"
        matched = self._match(fi.desc, fj.desc, screen=True)
        if isinstance(matched, str):
            return None, matched
        m_i, m_j = matched
        if m_i.shape[0] < cfg.min_inliers:
            return None, f"{m_i.shape[0]} descriptor matches < {cfg.min_inliers}"
        rng = np.random.default_rng([cfg.seed, i, max(j, 0), 0 if feats_j is None else 1])
        T, inl = ransac_rigid(fj.points[m_j], fi.points[m_i], cfg.ransac_threshold, self._ransac_budget(), rng)
        n_in = int(inl.sum())
        if n_in < cfg.min_inliers:
            return None, f"{n_in} RANSAC inliers < {cfg.min_inliers}"
        ratio = n_in / m_i.shape[0]
        if ratio < cfg.min_inlier_ratio:
            return None, f"inlier ratio {ratio:.2f} < {cfg.min_inlier_ratio}"
        info = point_information(fj.points[m_j][inl], T, cfg.ransac_threshold / 2.0)
        if feats_j is None:
            # The cheap drift check on the RANSAC pose first: the dense refinement (the costly
            # step) may move it only by refine_max_*, so a pose far outside the budget fails anyway.
            why = self._drift_check(i, j, T)
            if why:
                return None, why
        if refine is not None and feats_j is None and i in self._keyframes and j in self._keyframes:
            kf_i, kf_j = self._change_masked(i, j, T)
            est = refine(kf_i, kf_j, T)
            if not isinstance(est, OdometryEstimate) or not est.ok:
                why = getattr(est, "reason", "") or "not ok"
                return None, f"dense refinement failed ({why})"
            delta = inverse(T) @ est.T_ref_cur
            dt, dr = pose_difference(T, est.T_ref_cur)
            if dt > cfg.refine_max_translation or dr > cfg.refine_max_rotation_deg:
                return None, f"dense refinement moved the pose {dt:.3f} m / {dr:.1f} deg from the RANSAC pose"
            # The two estimates are independent (ORB points vs pixels), the dense one the finer, so
            # what refinement changes must lie within the RANSAC pose's own uncertainty (its 3D-3D
            # information). A dense alignment that slid into another minimum moves it further: on
            # synth room --loop seed 2 (1800 frames) loop 0-96 had RANSAC 6 mm / 0.17 deg from the
            # truth, refined 63 mm / 4.5 deg (inside refine_max_*), chi2 2437; the true loop 0-95
            # beside it 0.4; true loops whose RANSAC pose was a few cm off reach ~90 on synth rooms
            # and ~200 on fr1_rpy (BENCHMARKS.md, issue 6).
            e = se3_log(delta)
            chi2 = float(e @ info @ e)
            self._last_refine_chi2 = chi2
            if cfg.refine_max_chi2 > 0.0 and chi2 > cfg.refine_max_chi2:
                return None, (f"dense refinement disagrees with RANSAC: chi2 {chi2:.1f} > {cfg.refine_max_chi2:g} "
                              f"({dt:.3f} m / {dr:.2f} deg)")
            T, info = est.T_ref_cur, est.information
            # The refined pose must stay within the drift budget too (the RANSAC pose was checked).
            why = self._drift_check(i, j, T)
            if why:
                return None, why
        loop = LoopConstraint(i, j, T, info, n_in, self._times.get(i, 0.0), self._times.get(j, 0.0))
        return loop, ""

    def _change_masked(self, i: int, j: int, T_i_j: np.ndarray) -> tuple[Keyframe, Keyframe]:
        """Keyframes i and j for the dense refinement, their masks grown by what changed between them.

        A keyframe's mask holds what the motion check saw when it was made; keyframe 0's has no
        earlier view at all, and it is the older end of every loop that closes a first lap.
        Under the RANSAC pose, a pixel of the older keyframe i that sees something in front of
        the surface keyframe j sees there (``changed_pixels``) is masked for the alignment: a
        mover left in keyframe 0 pulled the refined loop by 1-4 mm / 0.1 deg on synth room
        --loop seed 1 (0.3-0.8 mm with it, BENCHMARKS.md issue 6). The new keyframe j keeps its
        own mask (the motion check made it from the frames just before). When i's mask grew, i
        is handed on with id -1 - (i << 32 | j): its preparation differs from the stored
        keyframe's, so a cache of preparations by id must not mix them up (a pair is verified
        once).
        """
        from dataclasses import replace

        kf_i, kf_j = self._unpacked(i), self._unpacked(j)
        cfg = self.cfg
        if not cfg.change_mask:
            return kf_i, kf_j
        changed = changed_pixels(kf_i.frame.depth, kf_j.frame.depth, T_i_j, self.cam, cfg.change_tolerance,
                                 cfg.change_relative, kf_j.mask)
        if cfg.change_dilate_px > 0 and changed.any():
            k = 2 * cfg.change_dilate_px + 1
            changed = cv2.dilate(changed.view(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        old = np.zeros(changed.shape, bool) if kf_i.mask is None else np.asarray(kf_i.mask, dtype=bool)
        grown = old | changed
        if np.count_nonzero(grown) == np.count_nonzero(old):
            return kf_i, kf_j
        return replace(kf_i, id=-1 - ((int(i) << 32) | int(j)), mask=grown), kf_j

    def _ransac_budget(self) -> int:
        """Most RANSAC hypotheses worth drawing: enough to find an all-inlier sample of 3 with
        probability 0.999 when the inlier ratio is min_inlier_ratio (a lower ratio is rejected
        anyway), capped by ransac_iterations. Candidates that fail spend no more than that."""
        cfg = self.cfg
        w3 = cfg.min_inlier_ratio ** 3
        if w3 <= 0.0:
            return cfg.ransac_iterations
        if w3 >= 1.0:
            return min(cfg.ransac_iterations, 1)
        return min(cfg.ransac_iterations, int(np.ceil(np.log(1e-3) / np.log(1.0 - w3))))

    def _drift_check(self, i: int, j: int, T_i_j: np.ndarray) -> str:
        """'' if the loop's correction of the estimated relative pose fits the drift budget.

        Odometry drifts by a fraction of the distance travelled; a match that would move the
        estimate by more (a repeated texture seen on another wall, a symmetric room) is wrong.
        """
        cfg = self.cfg
        path = abs(self._path[j] - self._path[i])
        dt, dr = pose_difference(inverse(self._poses[i]) @ self._poses[j], T_i_j)
        max_t = cfg.max_drift_ratio * path + cfg.max_drift_offset
        max_r = cfg.max_drift_rotation_deg_per_m * path + cfg.max_drift_rotation_offset_deg
        if dt > max_t or dr > max_r:
            return (f"correction {dt:.2f} m / {dr:.1f} deg exceeds the drift budget {max_t:.2f} m / {max_r:.1f} deg "
                    f"after {path:.1f} m")
        return ""

    def _match(self, di: np.ndarray, dj: np.ndarray, screen: bool = False):
        """Nearest neighbours that pass Lowe's ratio test and the distance limit, one per keypoint of i.

        The two nearest descriptors of i for every descriptor of j come from cv2.batchDistance,
        the kernel cv2.BFMatcher.knnMatch runs (same neighbours, same tie order), as arrays:
        knnMatch's DMatch objects cost ~1 ms of python per verification on top.

        screen: every ``prematch_every``-th descriptor of j is matched first; when at most
        ``prematch_max`` of them match, a reason (str) is returned instead of the matches: the
        pair has fewer than ``min_inliers`` matches all but certainly (with 30 matches over all, a
        quarter of them sampled shows at most 1 with probability 0.2 %). Each descriptor's
        neighbours do not depend on the others, so otherwise the rest are matched and the result
        is exactly the one-pass result. Most candidates fail at the match count (synth rooms:
        ~236 of ~246 verifications per 900 frames, ~5 ms CPU each), and matching is their cost.
        """
        bi, bj = np.ascontiguousarray(di).view(np.uint8), np.ascontiguousarray(dj).view(np.uint8)
        if bi.shape[0] < 2 or bj.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        cfg = self.cfg
        every = cfg.prematch_every
        if screen and every > 1 and bj.shape[0] >= 2 * every:
            first = np.zeros(bj.shape[0], bool)
            first[::every] = True
            d1, n1 = cv2.batchDistance(np.ascontiguousarray(bj[first]), bi, cv2.CV_32S,
                                       normType=cv2.NORM_HAMMING, K=2)
            hits = int(np.count_nonzero(self._good(d1, n1)))
            if hits <= cfg.prematch_max:
                return (f"{hits} of {int(first.sum())} sampled descriptors matched (every {every}th: ~{hits * every} "
                        f"matches < {cfg.min_inliers})")
            d2, n2 = cv2.batchDistance(np.ascontiguousarray(bj[~first]), bi, cv2.CV_32S,
                                       normType=cv2.NORM_HAMMING, K=2)
            dist = np.empty((bj.shape[0], 2), d1.dtype)
            nn = np.empty((bj.shape[0], 2), n1.dtype)
            dist[first], nn[first], dist[~first], nn[~first] = d1, n1, d2, n2
        else:
            dist, nn = cv2.batchDistance(bj, bi, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
        good = self._good(dist, nn)
        mj = np.flatnonzero(good).astype(np.int64)
        mi = nn[good, 0].astype(np.int64)
        # One match per keypoint of i: keep the first (queries are unique already).
        _, first = np.unique(mi, return_index=True)
        first.sort()
        return mi[first], mj[first]

    def _good(self, dist: np.ndarray, nn: np.ndarray) -> np.ndarray:
        """Which (N, 2) nearest-neighbour results pass the distance limit and Lowe's ratio test."""
        a, b = dist[:, 0], dist[:, 1]
        return (nn[:, 1] >= 0) & (a <= self.cfg.max_descriptor_distance) & (a < self.cfg.ratio_test * b)

    # ---- relocalisation ------------------------------------------------------------------------

    def query(self, frame: RGBDFrame, mask: np.ndarray | None = None) -> Relocalization | None:
        """Relocalise a frame: the best verified keyframe and T_kf_cur, or None."""
        if self.vocabulary is None or not self._ids:
            return None
        feats = self.features(frame, mask)
        words, weights = self.vocabulary.bow(feats.desc)
        scores = self._scores(words, weights)
        order = np.argsort(-scores, kind="stable")
        best = None
        tried: list[int] = []
        for r in order[: 4 * self.cfg.candidates]:
            if scores[r] <= 0 or len(tried) >= self.cfg.candidates:
                break
            if any(abs(int(r) - t) <= self.cfg.island_size for t in tried):
                continue
            tried.append(int(r))
            loop, _ = self._verify(self._ids[int(r)], -1, None, feats_j=feats)
            if loop is not None and (best is None or loop.inliers > best.inliers):
                best = Relocalization(self._ids[int(r)], loop.T_i_j, loop.inliers, float(scores[r]))
        return best

    # ---- checkpoint / resume -------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything needed to continue identically (keyframes included, for refinement)."""
        return {
            "version": STATE_VERSION,
            "ids": list(self._ids),
            "features": {k: (f.desc, f.points, f.pixels) for k, f in self._features.items()},
            "poses": dict(self._poses), "times": dict(self._times), "path": dict(self._path),
            "keyframes": dict(self._keyframes),
            # Spilled images go as SpillStore references: the checkpoint writer does not append
            # the ones it already holds again (dynslam.io.checkpoint).
            "images": {k: self._images.state_entry(k) for k in self._keyframes},
            "vocabulary": None if self.vocabulary is None else self.vocabulary.state(),
            "hypotheses": [{k: v for k, v in h.items()} for h in self._hypotheses],
            "accepted": sorted(self._accepted),
        }

    def load_state_dict(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
            found = state.get("version") if isinstance(state, dict) else None
            raise LoopError(f"loop detector state: version {found}, expected {STATE_VERSION} (a checkpoint of "
                            "an older dynslam: run again without --resume)")
        self._reset()
        self._ids = list(state["ids"])
        self._row = {k: r for r, k in enumerate(self._ids)}
        self._features = {k: _StoredFeatures.stored(_Features(*v), self.cam) for k, v in state["features"].items()}
        self._poses = dict(state["poses"])
        self._times = dict(state["times"])
        self._path = dict(state["path"])
        for k in self._ids:
            self._put_row(k)
        self._keyframes = dict(state["keyframes"])
        for k in self._keyframes:
            self._images.put(k, state["images"][k])
        self._unpack_cache.clear()
        if state["vocabulary"] is not None:
            v = state["vocabulary"]
            self.vocabulary = Vocabulary(v["centers"], v["children"], v["words"], v["idf"])
            self._index = InvertedIndex(self.vocabulary.size)
            for k in self._ids:
                self._index_keyframe(k)
        self._hypotheses = list(state["hypotheses"])
        self._accepted = {tuple(a) for a in state["accepted"]}
        # The recent ones are pruned by age at the next keyframe, as in an uninterrupted run.
        self._closed = sorted(self._accepted, key=lambda a: self._row[a[1]])
