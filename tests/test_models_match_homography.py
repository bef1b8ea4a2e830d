import cv2
import numpy as np
import pytest

from models.homography import HomographyConfig, estimate_homography, residuals_px
from models.match import SIMILARITY_TIE, MatchConfig, MatchScan, match_features
from models.register import Staged, verify
from models.types import Features


def random_features(n: int, seed: int, size: int = 500) -> Features:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 32)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    xy = rng.uniform(0, size, (n, 2)).astype(np.float32)
    return Features(xy, np.ones(n, np.float32), d, (size, size))


def test_mutual_nn_finds_permuted_copies() -> None:
    a = random_features(200, 0)
    perm = np.random.default_rng(1).permutation(200)
    b = a.subset(perm)
    m = match_features(a, b)
    assert len(m) == 200
    assert np.array_equal(perm[m.index1], m.index0)


def test_ratio_test_drops_ambiguous() -> None:
    a = random_features(50, 0)
    dup = Features(np.r_[a.xy, a.xy], np.r_[a.scores, a.scores],
                   np.r_[a.descriptors, a.descriptors], a.image_size)
    assert len(match_features(a, dup, MatchConfig(ratio=0.9, mutual=False))) == 0
    assert len(match_features(a, dup, MatchConfig(ratio=1.0, mutual=False))) == 50


def _twin_pair(seed: int, ulps: int) -> tuple[Features, Features]:
    """One query and a reference holding its descriptor and a twin of it whose every
    component is ``ulps`` float32 steps away (renormalised only by rounding): whatever the
    BLAS summation order, the two similarities differ by a few ulps."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(1, 128)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    twin = d.copy()
    for _ in range(ulps):
        twin = np.nextafter(twin, np.float32(np.inf) * np.sign(twin)).astype(np.float32)
    query = Features(np.zeros((1, 2), np.float32), np.ones(1, np.float32), d, (10, 10))
    ref = Features(np.zeros((2, 2), np.float32), np.ones(2, np.float32), np.r_[d, twin],
                   (10, 10))
    return query, ref


@pytest.mark.parametrize("ulps", [1, 4])
def test_ratio_test_drops_a_twin_a_few_ulps_away(ulps: int) -> None:
    """The two candidates are equally good: the ratio test rejects the match, whichever of
    them rounds higher."""
    for seed in range(20):
        query, ref = _twin_pair(seed, ulps)
        sims = (query.descriptors @ ref.descriptors.T)[0]
        assert abs(float(sims[0] - sims[1])) <= SIMILARITY_TIE
        assert len(match_features(query, ref, MatchConfig(ratio=0.95, mutual=False))) == 0
        assert len(match_features(query, ref, MatchConfig(ratio=1.0, mutual=False))) == 1


def test_ratio_test_keeps_a_better_candidate_just_above_the_tie() -> None:
    """A rival whose similarity is lower than the best by just more than the tolerance is a
    genuinely worse candidate: the match survives a ratio of 0.95."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=128)
    d /= np.linalg.norm(d)
    other = rng.normal(size=128)
    other -= (other @ d) * d
    other /= np.linalg.norm(other)
    gap = 3 * SIMILARITY_TIE  # similarity of the rival: 1 − gap
    rival = (1 - gap) * d + np.sqrt(1 - (1 - gap) ** 2) * other
    query = Features(np.zeros((1, 2), np.float32), np.ones(1, np.float32),
                     d[None].astype(np.float32), (10, 10))
    ref = Features(np.zeros((2, 2), np.float32), np.ones(2, np.float32),
                   np.stack([d, rival]).astype(np.float32), (10, 10))
    sims = (query.descriptors @ ref.descriptors.T)[0]
    assert SIMILARITY_TIE < float(sims[0] - sims[1]) < 4 * SIMILARITY_TIE
    m = match_features(query, ref, MatchConfig(ratio=0.95, mutual=False))
    assert len(m) == 1 and int(m.index1[0]) == 0


def brute_force(q: np.ndarray, r: np.ndarray, config: MatchConfig) -> np.ndarray:
    """Reference implementation on the full similarity matrix: (index0, index1) rows."""
    sims = q @ r.T
    order = np.argsort(-sims, axis=1)
    s1 = sims[np.arange(len(q)), order[:, 0]]
    s2 = sims[np.arange(len(q)), order[:, 1]]
    keep = s1 >= config.min_similarity
    if config.ratio < 1.0:
        keep &= np.sqrt(np.maximum(2 - 2 * s1, 0)) < config.ratio * np.sqrt(
            np.maximum(2 - 2 * s2, 0))
    if config.mutual:
        keep &= np.argmax(sims, axis=0)[order[:, 0]] == np.arange(len(q))
    idx = np.nonzero(keep)[0]
    return np.stack([idx, order[idx, 0]], axis=1)


def noisy_copies(seed: int, n_ref: int, n_copies: int, n_other: int,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(queries, references), unit 32-d: noisy copies of some references, then unrelated."""
    rng = np.random.default_rng(seed)
    ref = rng.normal(size=(n_ref, 32)).astype(np.float32)
    q = ref[rng.choice(n_ref, n_copies, replace=False)] + rng.normal(0, 0.6, (n_copies, 32))
    q = np.vstack([q, rng.normal(size=(n_other, 32))]).astype(np.float32)
    for arr in (ref, q):
        arr /= np.linalg.norm(arr, axis=1, keepdims=True)
    return q, ref


def feats(d: np.ndarray) -> Features:
    """Descriptors only (positions and scores do not take part in matching)."""
    return Features(np.zeros((len(d), 2), np.float32), np.ones(len(d), np.float32), d, (10, 10))


@pytest.mark.parametrize("chunk", [4096, 37])
def test_single_pass_equals_brute_force(chunk: int) -> None:
    q, ref = noisy_copies(4, 900, 300, 100)
    for config in (MatchConfig(chunk=chunk), MatchConfig(ratio=1.0, chunk=chunk),
                   MatchConfig(ratio=0.8, min_similarity=0.5, chunk=chunk),
                   MatchConfig(mutual=False, chunk=chunk)):
        got = match_features(feats(q), feats(ref), config)
        expected = brute_force(q, ref, config)
        assert len(got) > 50
        assert np.array_equal(np.stack([got.index0, got.index1], axis=1), expected)


def test_a_scan_by_prefixes_equals_brute_force_on_each_prefix() -> None:
    """``MatchScan.matches(k)`` is brute force on the first k query rows; growing k scans
    only the new rows and ends at ``match_features``; shrinking it is refused."""
    q, ref = noisy_copies(8, 700, 250, 80)
    config = MatchConfig(chunk=37)
    scan = MatchScan(feats(q), feats(ref), config)
    for k in (100, 101, 330):
        got = scan.matches(k)
        assert scan.scanned == k and len(got) > 20
        assert np.array_equal(np.stack([got.index0, got.index1], axis=1),
                              brute_force(q[:k], ref, config))
    with pytest.raises(ValueError):
        scan.matches(50)


def test_staged_verification_keeps_a_strong_first_pass_else_matches_every_keypoint() -> None:
    """The strongest keypoints alone when their homography has enough inliers and passes the
    check; otherwise every keypoint, with the same matches as an unstaged verification."""
    rng = np.random.default_rng(9)
    n = 600
    xy0 = rng.uniform(0, 500, (n, 2)).astype(np.float32)
    xy1 = (xy0 + np.array([40.0, -25.0], np.float32)).astype(np.float32)
    desc = rng.normal(size=(n, 32)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    noisy = desc + rng.normal(0, 0.15, desc.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    ref = Features(xy1, np.ones(n, np.float32), desc, (600, 600))
    frame = Features(xy0, np.linspace(1, 0, n, dtype=np.float32), noisy, (600, 600))
    staged = Staged(keypoints=200, accept_inliers=60)
    v = verify(frame, ref, staged=staged)
    assert v.rows == 200 and v.homography.n_inliers >= 60
    assert v.matches.index0.max() < 200
    refused = verify(frame, ref, staged=staged, check=lambda m: "implausible")
    plain = verify(frame, ref)
    assert refused.rows == n == plain.rows
    assert np.array_equal(refused.matches.index0, plain.matches.index0)
    assert np.array_equal(refused.matches.index1, plain.matches.index1)
    weak = Staged(keypoints=200, accept_inliers=500)  # the first pass cannot reach it
    assert verify(frame, ref, staged=weak).rows == n


def test_homography_recovered_with_outliers() -> None:
    H = np.array([[0.9, -0.2, 30], [0.25, 1.1, -12], [1e-4, -2e-4, 1]])
    rng = np.random.default_rng(2)
    p0 = rng.uniform(0, 500, (300, 2))
    p1 = cv2.perspectiveTransform(p0[None], H)[0] + rng.normal(0, 0.3, (300, 2))
    p1[:120] = rng.uniform(0, 500, (120, 2))  # 40 % outliers
    res = estimate_homography(p0, p1)
    assert res.ok and res.n_inliers >= 170
    corners = np.array([[[0, 0], [500, 0], [500, 500], [0, 500]]], np.float64)
    err = cv2.perspectiveTransform(corners, res.matrix) - cv2.perspectiveTransform(corners, H)
    assert np.abs(err).max() < 0.5


def _corner_error(matrix: np.ndarray, truth: np.ndarray, size: int = 256) -> float:
    c = np.array([[[0, 0], [size, 0], [size, size], [0, size]]], np.float64)
    return float(np.linalg.norm(cv2.perspectiveTransform(c, matrix)[0]
                                - cv2.perspectiveTransform(c, truth)[0], axis=1).mean())


def _clustered_matches(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tilted pair's matches: clustered in the middle of a 256² crop (its overlap), 0.3 px
    noise, 10 % near misses 3–8 px off and 20 % random outliers."""
    H = np.array([[0.9, 0.25, 20], [-0.1, 0.7, 30], [1.5e-3, -1e-3, 1.0]])
    rng = np.random.default_rng(seed)
    p0 = rng.uniform(60, 200, (240, 2))
    p1 = cv2.perspectiveTransform(p0[None], H)[0] + rng.normal(0, 0.3, (240, 2))
    near = rng.choice(240, 25, replace=False)
    angle, r = rng.uniform(0, 2 * np.pi, 25), rng.uniform(3, 8, 25)
    p1[near] += np.c_[np.cos(angle), np.sin(angle)] * r[:, None]
    far = rng.choice(np.setdiff1d(np.arange(240), near), 50, replace=False)
    p1[far] = rng.uniform(0, 256, (50, 2))
    return p0, p1, H


@pytest.mark.parametrize("seed", range(6))
def test_refit_corrects_magsac_on_clustered_matches(seed: int) -> None:
    """MAGSAC++ alone leaves the crop's corners ~1–2 px off here; the least-squares refit on
    the matches within 1.5 px brings them under 0.6 px, and its inliers are its own."""
    p0, p1, H = _clustered_matches(seed)
    cv2.setRNGSeed(seed)
    plain = estimate_homography(p0, p1, HomographyConfig(refit_px=0))
    cv2.setRNGSeed(seed)
    refit = estimate_homography(p0, p1)
    assert plain.ok and refit.ok
    assert plain.matrix is not None and refit.matrix is not None
    assert _corner_error(refit.matrix, H) < 0.6
    assert _corner_error(refit.matrix, H) < _corner_error(plain.matrix, H)
    assert np.array_equal(refit.inliers, residuals_px(refit.matrix, p0, p1) <= 3.0)
    assert refit.n_inliers >= 160


def test_refit_off_is_plain_magsac() -> None:
    p0, p1, _ = _clustered_matches(0)
    cv2.setRNGSeed(0)
    matrix, mask = cv2.findHomography(p0, p1, cv2.USAC_MAGSAC, 3.0, maxIters=10_000,
                                      confidence=0.9999)
    cv2.setRNGSeed(0)
    res = estimate_homography(p0, p1, HomographyConfig(refit_px=0))
    assert res.matrix is not None
    assert np.allclose(res.matrix, matrix / matrix[2, 2])
    assert np.array_equal(res.inliers, mask.ravel().astype(bool))


def test_random_matches_are_rejected() -> None:
    rng = np.random.default_rng(3)
    res = estimate_homography(rng.uniform(0, 500, (200, 2)), rng.uniform(0, 500, (200, 2)),
                              HomographyConfig(min_inliers=15))
    assert not res.ok and res.reason and res.n_inliers == 0


def test_too_few_matches() -> None:
    res = estimate_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    assert not res.ok and "matches" in res.reason
