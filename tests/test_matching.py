"""sand_jax.matching against a brute-force NumPy transcription of kornia's matcher semantics,
against kornia itself (when installed), and the keypoint helpers against OpenCV / NumPy."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpy_reference  # tests/ is on sys.path under pytest
import sand_jax.matching as matching

MODES = ("nn", "mnn", "snn", "smnn")
TH = {"nn": None, "mnn": None, "snn": 0.85, "smnn": 0.9}


# ------------------------------------------------------------------------------ reference


def ref_distances(d1, d2, binary=False):
    """All-pairs distances, directly: float64 L2, or Hamming on packed bits."""
    if binary:
        b1 = np.unpackbits(np.asarray(d1, np.uint8), axis=1).astype(np.int64)
        b2 = np.unpackbits(np.asarray(d2, np.uint8), axis=1).astype(np.int64)
        return np.abs(b1[:, None, :] - b2[None, :, :]).sum(-1).astype(np.float64)
    d1, d2 = np.asarray(d1, np.float64), np.asarray(d2, np.float64)
    return np.sqrt(((d1[:, None, :] - d2[None, :, :]) ** 2).sum(-1))


def ref_match(dm, mode, th=None):
    """kornia.feature's documented semantics on a distance matrix (inf = not a candidate):
    first index of tied minima; the second-nearest counts multiplicity; ratio <= th; rows in
    desc1's order, mnn with more rows than columns in desc2's order; a row needs a finite
    nearest (and, for ratio tests, a finite second-nearest) candidate."""
    n1, n2 = dm.shape
    if n1 == 0 or n2 == 0:
        return np.zeros((0, 1)), np.zeros((0, 2), np.int64)
    j = np.argmin(dm, axis=1)  # numpy: first of ties
    first = dm[np.arange(n1), j]
    i_of = np.argmin(dm, axis=0)
    srt1 = np.sort(dm, axis=1)
    srt2 = np.sort(dm, axis=0)
    second1 = srt1[:, 1] if n2 > 1 else np.full(n1, np.inf)
    second2 = srt2[1, :] if n1 > 1 else np.full(n2, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio1 = first / second1
        ratio2 = dm.min(axis=0) / second2
    rows, scores = [], []
    for i in range(n1):
        if not np.isfinite(first[i]):
            continue
        mutual = i_of[j[i]] == i
        if mode == "nn":
            ok, s = True, first[i]
        elif mode == "mnn":
            ok, s = mutual, first[i]
        elif mode == "snn":
            ok, s = np.isfinite(second1[i]) and ratio1[i] <= th, ratio1[i]
        else:
            ok = mutual and np.isfinite(second1[i]) and np.isfinite(second2[j[i]]) and (
                ratio1[i] <= th and ratio2[j[i]] <= th)
            s = max(ratio1[i], ratio2[j[i]])
        if ok:
            rows.append((i, j[i]))
            scores.append(s)
    idx = np.array(rows, np.int64).reshape(-1, 2)
    scores = np.array(scores, np.float64).reshape(-1, 1)
    if mode == "mnn" and n1 > n2:
        order = np.argsort(idx[:, 1], kind="stable")
        idx, scores = idx[order], scores[order]
    return scores, idx


def call(mode, d1, d2, **kw):
    fn = getattr(matching, f"match_{mode}")
    if TH[mode] is not None:
        return fn(d1, d2, TH[mode], **kw)
    return fn(d1, d2, **kw)


@pytest.fixture(scope="module")
def float_sets():
    rng = np.random.default_rng(0)
    return rng.normal(size=(150, 16)).astype(np.float32), rng.normal(size=(230, 16)).astype(np.float32)


# ------------------------------------------------------------------------------ matchers


@pytest.mark.parametrize("mode", MODES)
def test_matchers_equal_the_numpy_reference(float_sets, mode):
    """Both orders (N1 < N2 and N1 > N2), several chunks that do not divide N1."""
    a, b = float_sets
    for d1, d2 in ((a, b), (b, a)):
        dist, idx = call(mode, d1, d2, chunk_rows=37)
        rdist, ridx = ref_match(ref_distances(d1, d2), mode, TH[mode])
        assert idx.shape == ridx.shape and dist.shape == (len(ridx), 1)
        np.testing.assert_array_equal(idx, ridx)
        np.testing.assert_allclose(dist, rdist, rtol=1e-5, atol=1e-5)
        assert len(idx) > 5  # the test says something


@pytest.fixture(scope="module")
def hamming_sets():
    """One byte per descriptor: distances 0..8 with many exact ties, so the lower-index rule and
    the multiplicity of the second-nearest decide the result."""
    rng = np.random.default_rng(1)
    d1 = rng.integers(0, 256, size=(90, 1), dtype=np.uint8)
    d2 = rng.integers(0, 256, size=(70, 1), dtype=np.uint8)
    d1[5] = d2[3] = d2[40] = 77  # an exact tie at distance 0
    return d1, d2


@pytest.mark.parametrize("mode", MODES)
def test_hamming_with_ties_equals_the_reference(hamming_sets, mode):
    d1, d2 = hamming_sets
    dm = ref_distances(d1, d2, binary=True)
    dist, idx = call(mode, d1, d2, binary=True, chunk_rows=16)
    rdist, ridx = ref_match(dm, mode, TH[mode])
    np.testing.assert_array_equal(idx, ridx)
    np.testing.assert_allclose(dist, rdist, rtol=1e-6)
    if mode == "nn":
        assert tuple(idx[5]) == (5, 3)  # the first of the tied pair


def test_window_and_masks_equal_the_reference():
    rng = np.random.default_rng(2)
    d1, d2 = rng.normal(size=(60, 8)).astype(np.float32), rng.normal(size=(80, 8)).astype(np.float32)
    p1, p2 = rng.uniform(0, 50, (60, 2)).astype(np.float32), rng.uniform(0, 50, (80, 2)).astype(np.float32)
    win = matching.Window(-20.0, -1.0, -4.0, 4.0)  # a stereo-like band
    mask2 = rng.uniform(size=80) > 0.2
    delta = p2[None] - p1[:, None]
    inside = (delta[..., 0] >= -20) & (delta[..., 0] <= -1) & (np.abs(delta[..., 1]) <= 4)
    dm_window = np.where(inside, ref_distances(d1, d2), np.inf)
    dm_masked = np.where(inside & mask2[None], ref_distances(d1, d2), np.inf)
    for mode in MODES:
        dist, idx = call(mode, d1, d2, points1=p1, points2=p2, window=win, chunk_rows=7)
        rdist, ridx = ref_match(dm_window, mode, TH[mode])
        np.testing.assert_array_equal(idx, ridx)
        np.testing.assert_allclose(dist, rdist, rtol=1e-5, atol=1e-5)
        assert len(ridx) > 3
        # Masked-out candidates through match_masked (desc1's order, every row with a flag).
        _, i, v = matching.match_masked(d1, d2, mode=mode, th=TH[mode] or 0.0, mask2=mask2,
                                        points1=p1, points2=p2, window=win, chunk_rows=7)
        _, ridx = ref_match(dm_masked, mode, TH[mode])
        np.testing.assert_array_equal(np.asarray(i)[np.asarray(v)], ridx[np.argsort(ridx[:, 0])])
        assert len(ridx) > 3


def test_jit_gives_the_same_matches(float_sets):
    a, b = float_sets
    fn = jax.jit(lambda x, y: matching.match_masked(x, y, mode="smnn", th=0.9, chunk_rows=37))
    s1, i1, v1 = fn(jnp.asarray(a), jnp.asarray(b))
    s2, i2, v2 = matching.match_masked(a, b, mode="smnn", th=0.9, chunk_rows=37)
    np.testing.assert_array_equal(np.asarray(i1)[np.asarray(v1)], np.asarray(i2)[np.asarray(v2)])
    assert s1.shape == (150, 1) and i1.shape == (150, 2) and v1.shape == (150,)


def test_chunks_bound_the_memory():
    """XLA's own buffer accounting: with 512-row chunks, 4096 x 4096 needs well under one full
    distance matrix (64 MiB) of temporaries."""
    n = 4096
    x = jax.ShapeDtypeStruct((n, 32), jnp.float32)
    fn = jax.jit(lambda a, b: matching.match_masked(a, b, mode="smnn", chunk_rows=512))
    stats = fn.lower(x, x).compile().memory_analysis()
    if stats is None:
        pytest.skip("this backend reports no memory analysis")
    full = n * n * 4
    assert stats.temp_size_in_bytes < full / 2, stats.temp_size_in_bytes


def test_empty_and_single_rows():
    d = np.ones((3, 4), np.float32)
    for mode in MODES:
        dist, idx = call(mode, d[:0], d)
        assert dist.shape == (0, 1) and idx.shape == (0, 2)
        dist, idx = call(mode, d, d[:0])
        assert dist.shape == (0, 1) and idx.shape == (0, 2)
    # The ratio tests need a second candidate (kornia returns nothing with one row in desc2).
    assert len(matching.match_snn(d, d[:1], 0.99)[1]) == 0
    assert len(matching.match_nn(d, d[:1])[1]) == 3


def test_bad_inputs_name_the_problem():
    a = np.zeros((4, 8), np.float32)
    with pytest.raises(ValueError, match="share D"):
        matching.match_nn(a, np.zeros((4, 7), np.float32))
    with pytest.raises(ValueError, match="packed uint8"):
        matching.match_nn(a, a, binary=True)
    with pytest.raises(ValueError, match="needs points1"):
        matching.match_nn(a, a, window=matching.Window(0, 1, 0, 1))
    with pytest.raises(ValueError, match="mode"):
        matching.match_masked(a, a, mode="knn")
    image = np.zeros((16, 16), np.uint8)
    for detect in (matching.detect_orb, matching.detect_gftt):  # 10**9 was a std::bad_alloc
        for n in (10**9, 0, 2.5):
            with pytest.raises(ValueError, match=f"max_keypoints must be an integer 1..{matching.MAX_DETECT}"):
                detect(image, max_keypoints=n)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_rows_never_match_and_leave_the_others_unchanged(bad):
    """One NaN or inf row in either set is a masked row: it never matches, and every other
    row's match is the one it has without it (unmasked, one NaN made every row fail)."""
    from sand_jax.evaluation.keypoint_matching import mutual_nearest_neighbours

    rng = np.random.default_rng(3)
    a = rng.normal(size=(40, 16)).astype(np.float32)
    b = np.concatenate([a[rng.permutation(40)] + 0.1 * rng.normal(size=(40, 16)),
                        rng.normal(size=(10, 16))]).astype(np.float32)  # most rows have a twin
    a_bad, b_bad = a.copy(), b.copy()
    a_bad[3, 5] = bad
    b_bad[7, 0] = bad
    keep_a, keep_b = np.delete(np.arange(40), 3), np.delete(np.arange(50), 7)
    for mode in MODES:
        dist, idx = call(mode, a_bad, b_bad)
        want_dist, want_idx = call(mode, a[keep_a], b[keep_b])
        assert len(want_idx) > 5
        np.testing.assert_array_equal(idx, np.stack([keep_a[want_idx[:, 0]], keep_b[want_idx[:, 1]]], axis=1))
        np.testing.assert_allclose(dist, want_dist, rtol=1e-5)
    got = mutual_nearest_neighbours(a_bad, b_bad)
    want = mutual_nearest_neighbours(a[keep_a], b[keep_b])
    assert len(want) > 5
    np.testing.assert_array_equal(got, np.stack([keep_a[want[:, 0]], keep_b[want[:, 1]]], axis=1))


def test_bad_windows_are_refused_naming_the_bound():
    a = np.zeros((4, 8), np.float32)
    p = np.zeros((4, 2), np.float32)
    with pytest.raises(ValueError, match="window: dx_lo must be a number or \\+-inf, got nan"):
        matching.Window(np.nan, 1, 0, 1)
    with pytest.raises(ValueError, match="window: dy_lo 2 > dy_hi 1, an empty window"):
        matching.Window(0, 1, 2, 1)
    with pytest.raises(ValueError, match="match_masked: window: dx_hi must be a number or"):
        matching.match_nn(a, a, points1=p, points2=p, window=(0, np.nan, 0, 1))
    with pytest.raises(ValueError, match="window must be"):
        matching.match_nn(a, a, points1=p, points2=p, window=(0, 1, 0))
    assert matching.Window(-np.inf, np.inf, 0, 0).dx_hi == np.inf  # open sides are fine


def test_kornia_gives_the_same_matches(float_sets, hamming_sets):
    torch = pytest.importorskip("torch")
    kf = pytest.importorskip("kornia.feature")
    a, b = float_sets
    for mode in MODES:
        for d1, d2 in ((a, b), (b, a)):
            args = () if TH[mode] is None else (TH[mode],)
            kd, ki = getattr(kf, f"match_{mode}")(torch.from_numpy(d1), torch.from_numpy(d2), *args)
            dist, idx = call(mode, d1, d2, chunk_rows=37)  # the compile of the reference test
            np.testing.assert_array_equal(idx, ki.numpy())
            # kornia's distances come from torch.cdist, which for more than 25 rows expands
            # |a|^2 + |b|^2 - 2ab in float32 (cancellation, and thread-dependent summation):
            # measured up to 2.7e-4 relative apart from the direct difference used here.
            np.testing.assert_allclose(dist, kd.numpy(), rtol=2e-3, atol=1e-4)
    # Hamming with ties: kornia on the Hamming matrix given as dm. (torch.topk may order tied
    # neighbours either way, but a tie makes the ratio 1, which every th < 1 rejects.)
    h1, h2 = hamming_sets
    dm = torch.from_numpy(ref_distances(h1, h2, binary=True))
    for mode in MODES:
        args = () if TH[mode] is None else (TH[mode],)
        kd, ki = getattr(kf, f"match_{mode}")(torch.zeros(len(h1), 1), torch.zeros(len(h2), 1), *args, dm=dm)
        dist, idx = call(mode, h1, h2, binary=True, chunk_rows=16)
        np.testing.assert_array_equal(idx, ki.numpy())
        np.testing.assert_allclose(dist, kd.numpy(), rtol=1e-6)


# ----------------------------------------------------------------------------- keypoints


def test_describe_samples_bilinearly_at_points_and_keypoints():
    rng = np.random.default_rng(4)
    dense = rng.normal(size=(12, 17, 5)).astype(np.float32)
    pts = np.array([[0.0, 0.0], [3.25, 7.5], [16.0, 11.0], [8.9, 0.4]], np.float32)
    want = np.stack([numpy_reference.bilinear(dense, x, y) for x, y in pts])
    np.testing.assert_allclose(np.asarray(matching.describe(dense, pts)), want, rtol=1e-5, atol=1e-6)
    kps = [cv2.KeyPoint(float(x), float(y), 7.0) for x, y in pts]
    np.testing.assert_allclose(np.asarray(matching.describe(dense, kps)), want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        matching.describe(dense, np.zeros((3, 3)))


@pytest.fixture(scope="module")
def photo():
    from skimage import data

    return cv2.resize(data.astronaut(), (200, 160), interpolation=cv2.INTER_AREA)


def test_detectors_are_opencvs(photo):
    gray = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
    kps = matching.detect_orb(photo, max_keypoints=300)
    direct = cv2.ORB_create(nfeatures=300, edgeThreshold=19, patchSize=31).detect(gray, None)
    assert sorted(k.pt for k in kps) == sorted(k.pt for k in direct)
    responses = [k.response for k in kps]
    assert responses == sorted(responses, reverse=True) and len(kps) > 100
    corners = matching.detect_gftt(photo, max_keypoints=200, min_distance=5.0)
    direct = cv2.goodFeaturesToTrack(gray, 200, 0.01, 5.0).reshape(-1, 2)
    assert sorted(map(tuple, matching.keypoint_array(corners).tolist())) == sorted(map(tuple, direct.tolist()))


def test_bucket_keeps_the_strongest_per_cell(photo):
    kps = matching.detect_orb(photo, max_keypoints=500)
    kept = matching.bucket(kps, (160, 200), grid=(2, 4), per_cell=5)
    pts = np.array([k.pt for k in kps])
    resp = np.array([k.response for k in kps])
    cell = np.minimum((pts[:, 1] * 2 / 160).astype(int), 1) * 4 + np.minimum((pts[:, 0] * 4 / 200).astype(int), 3)
    want = set()
    for c in range(8):
        members = np.flatnonzero(cell == c)
        want |= set(members[np.argsort(-resp[members], kind="stable")][:5].tolist())
    assert {kps.index(k) for k in kept} == want
