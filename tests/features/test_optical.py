"""Optical preprocessing and features: known transforms, exact fills, filters, Eq. 1-2, files."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from talkface.corpus.roles import MarkerRoles
from talkface.errors import DataError, ModelFormatError, NotFittedError, ParameterError
from talkface.features.optical import (
    OpticalConfig,
    OpticalTransform,
    clean_markers,
    compensate_head_motion,
    displacements,
    fill_gaps,
    marker_errors,
    neutral_frame,
    smooth_pose,
    spatial_denoise,
    truth_errors,
)
from talkface.geometry import kabsch
from talkface.signal import lowpass

LABELS = ("UL", "LL", "LCL", "LCR", "CH", "JWL", "JWR", "CKL", "CKR", "EBL", "EBR",
          "NR", "FH", "ZYL", "ZYR")
ROLES = MarkerRoles(labels=LABELS, head_reference=("NR", "FH", "ZYL", "ZYR"), nose_ridge="NR",
                    head_size_pair=("ZYL", "ZYR"), eyebrows=("EBL", "EBR"))
#: every step that is not a pure rigid motion switched off
RIGID_ONLY = OpticalConfig(lowpass_hz=None, head_pose_hz=None, spatial_denoise=False)


def synthetic_face(rng: np.random.Generator, T: int = 240, rank: int = 4,
                   amp: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Head-fixed markers (T, M, 3): a rigid skull and a face driven by `rank` smooth factors."""
    M = len(LABELS)
    neutral = rng.normal(0.0, 40.0, (M, 3))
    t = np.arange(T) / 120.0
    freqs = rng.uniform(0.5, 4.0, rank)
    factors = np.sin(2 * np.pi * freqs * t[:, None] + rng.uniform(0, 2 * np.pi, rank))
    loadings = rng.normal(0.0, amp, (rank, M, 3))
    rigid = [LABELS.index(n) for n in ROLES.head_reference]
    loadings[:, rigid] = 0.0
    return neutral + np.einsum("tr,rmk->tmk", factors, loadings), neutral


def random_motion(rng: np.random.Generator, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame random rotations (T, 3, 3) and translations (T, 3) mm."""
    return Rotation.random(T, random_state=rng).as_matrix(), rng.normal(0.0, 500.0, (T, 3))


def move(r: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.einsum("tij,tmj->tmi", r, x) + t[:, None, :]


def test_rigid_motion_is_removed_to_numerical_precision(rng):
    face, neutral = synthetic_face(rng)
    r, t = random_motion(rng, len(face))
    out, r_hat, _ = compensate_head_motion(move(r, t, face), neutral,
                                           ROLES.index(ROLES.head_reference))
    assert np.abs(out - face).max() < 1e-9
    assert np.abs(r_hat - np.swapaxes(r, 1, 2)).max() < 1e-12


def test_clean_markers_recovers_a_known_rigid_motion(rng):
    face, neutral = synthetic_face(rng)
    r, t = random_motion(rng, len(face))
    res = clean_markers(move(r, t, face), neutral[None], ROLES, RIGID_ONLY)
    keep = [LABELS.index(n) for n in res.labels]
    refs = set(ROLES.head_reference)
    assert res.labels == tuple(n for n in LABELS if n not in {"EBL", "EBR"} | refs)
    assert np.abs(res.markers - face[:, keep]).max() < 1e-9
    assert np.abs(res.neutral - neutral[keep]).max() < 1e-12


def test_clean_markers_recovers_rigid_motion_with_gaps(rng):
    face, neutral = synthetic_face(rng)
    r, t = random_motion(rng, len(face))
    rec = move(r, t, face)
    rec[50:80, LABELS.index("FH")] = np.nan  # a reference: 3 others remain, it gets weight 0
    res = clean_markers(rec, neutral[None], ROLES, RIGID_ONLY)
    keep = [LABELS.index(n) for n in res.labels]
    seen = ~res.filled
    assert np.abs(res.markers - face[:, keep])[seen].max() < 1e-9
    assert res.fill_report["FH"].frames_filled == 30


def test_neutral_frame_removes_the_motion_of_the_take(rng):
    _, neutral = synthetic_face(rng)
    r, t = random_motion(rng, 30)
    take = move(r, t, np.repeat(neutral[None], 30, axis=0))
    est = neutral_frame(take, ROLES)
    r0, t0 = kabsch(est, neutral)
    assert np.abs(est @ r0.T + t0 - neutral).max() < 1e-9


# ------------------------------------------------------------------------------- gap filling


def test_spline_fill_is_exact_for_a_cubic(rng):
    T = 100
    t = np.arange(T, dtype=float)
    x = np.zeros((T, 3, 3))
    for m in range(3):
        for k in range(3):
            c = rng.normal(size=4)
            x[:, m, k] = c[0] + c[1] * t + c[2] * t**2 / 50 + c[3] * t**3 / 5000
    rec = x.copy()
    rec[40:48, 1] = np.nan
    out, report = fill_gaps(rec, ["a", "b", "c"], config=OpticalConfig(max_spline_gap=10))
    assert np.abs(out - x).max() < 1e-9
    assert report["b"].gaps == ((40, 8, "spline"),)
    assert report["a"].frames_filled == 0


def test_low_rank_fill_reconstructs_long_and_edge_gaps(rng):
    face, _ = synthetic_face(rng, T=400, rank=4)
    r, t = random_motion(rng, 1)
    face = move(np.repeat(r, 400, 0), np.repeat(t, 400, 0), face)
    rec = face.copy()
    rec[100:160, 0] = np.nan    # long interior gap
    rec[:30, 3] = np.nan        # edge gaps, where a spline would extrapolate
    rec[370:, 5] = np.nan
    out, report = fill_gaps(rec, LABELS)
    assert np.abs(out - face).max() < 1e-6  # exact low rank: exact reconstruction
    assert report["UL"].gaps == ((100, 60, "pca"),)
    assert report["LCR"].frames_by("pca") == 30
    assert report["JWL"].frames_filled == 30


def test_low_rank_fill_with_noise_is_near_the_noise_level(rng):
    face, _ = synthetic_face(rng, T=400, rank=4)
    noisy = face + rng.normal(0.0, 0.2, face.shape)
    rec = noisy.copy()
    rec[150:200, 1] = np.nan
    out, _ = fill_gaps(rec, LABELS)
    err = np.linalg.norm(out[150:200, 1] - face[150:200, 1], axis=-1)
    assert np.sqrt(np.mean(err**2)) < 0.2 * np.sqrt(3)  # below the jitter of a seen marker
    assert np.array_equal(out[~np.isnan(rec)].reshape(-1), noisy[~np.isnan(rec)].reshape(-1))


def test_gap_no_other_marker_saw_falls_back_to_the_track(rng):
    face, _ = synthetic_face(rng, T=200)
    rec = face.copy()
    rec[60:90] = np.nan  # every marker missing in the same frames
    out, report = fill_gaps(rec, LABELS)
    assert np.isfinite(out).all()
    assert report["UL"].gaps == ((60, 30, "interp"),)


# ------------------------------------------------------------------------------- filters


def test_lowpass_keeps_slow_motion_and_removes_fast():
    t = np.arange(600) / 120.0
    slow = 3.0 * np.sin(2 * np.pi * 2.0 * t)
    fast = 0.5 * np.sin(2 * np.pi * 40.0 * t)
    out = lowpass((slow + fast)[:, None], 12.0)[:, 0]
    core = slice(60, -60)
    assert np.abs(out - slow)[core].max() < 1e-3   # zero phase: no delay, no gain change
    assert np.abs(lowpass(fast[:, None], 12.0)[core]).max() < 1e-3


def test_lowpass_keeps_a_line_up_to_the_edges():
    x = np.linspace(-5.0, 7.0, 200)[:, None]
    assert np.abs(lowpass(x, 12.0) - x).max() < 1e-3  # 12 mm of travel


def test_spatial_denoise_keeps_noise_free_motion_and_removes_isotropic_noise(rng):
    face, _ = synthetic_face(rng, T=600, rank=3, amp=5.0)
    assert np.abs(spatial_denoise(face, np.zeros_like(face), 12.0) - face).max() < 1e-9
    noisy = face + rng.normal(0.0, 0.3, face.shape)
    smooth = lowpass(noisy, 12.0)
    out = spatial_denoise(smooth, noisy - smooth, 12.0)
    before = np.sqrt(np.mean((smooth - face) ** 2))
    after = np.sqrt(np.mean((out - face) ** 2))
    assert after < 0.6 * before


def test_smooth_pose_keeps_a_slow_pose_track(rng):
    t = np.arange(480) / 120.0
    angles = np.stack([0.05 * np.sin(2 * np.pi * 0.3 * t), 0.03 * np.cos(2 * np.pi * 0.2 * t),
                       0.02 * t], axis=1)
    r = Rotation.from_rotvec(angles).as_matrix()
    trans = np.stack([10 * np.sin(2 * np.pi * 0.25 * t), 5 * t, 1400 + 0 * t], axis=1)
    r2, t2 = smooth_pose(r, trans, 4.0)
    assert np.allclose(np.linalg.det(r2), 1.0)
    assert np.abs(r2 - r).max() < 1e-4 and np.abs(t2 - trans).max() < 1e-2


def test_cleaning_does_not_depend_on_the_lab_frame(rng):
    # the same recording in another lab frame (turned, axes permuted, origin 2 m away) gives
    # the same cleaned face in that frame: the head pose is smoothed about the head, not about
    # the lab's origin (about the origin this was 0.01-0.03 mm off, the lever arm times the
    # correction that projects the smoothed rotations back onto rotations)
    face, neutral = synthetic_face(rng)
    r, t = random_motion(rng, len(face))
    rec = move(r, t, face) + rng.normal(0.0, 0.2, face.shape)
    take = np.repeat(neutral[None], 20, axis=0) + rng.normal(0.0, 0.2, (20,) + neutral.shape)
    q = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix() @ np.array(
        [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)
    b = np.array([1500.0, -300.0, 1400.0])
    cfg = OpticalConfig(drop_head_reference=False)
    a = clean_markers(rec, take, ROLES, cfg)
    c = clean_markers(rec @ q.T + b, take @ q.T + b, ROLES, cfg)
    assert np.abs(a.markers @ q.T + b - c.markers).max() < 1e-7
    assert np.abs(displacements(a.markers, a.neutral).reshape(len(face), -1, 3) @ q.T
                  - displacements(c.markers, c.neutral).reshape(len(face), -1, 3)).max() < 1e-7


def test_head_size_normalisation_makes_a_larger_face_give_the_same_features(rng):
    face, neutral = synthetic_face(rng)
    r, t = random_motion(rng, len(face))
    rec = move(r, t, face) + rng.normal(0.0, 0.2, face.shape)
    take = np.repeat(neutral[None], 20, axis=0) + rng.normal(0.0, 0.2, (20,) + neutral.shape)
    cfg = OpticalConfig(head_size_mm=130.0, drop_head_reference=False)  # keep the pair to check
    a = clean_markers(rec, take, ROLES, cfg)
    b = clean_markers(1.3 * rec, 1.3 * take, ROLES, cfg)
    assert np.abs(displacements(a.markers, a.neutral)
                  - displacements(b.markers, b.neutral)).max() < 1e-9
    pair = [a.labels.index(n) for n in ROLES.head_size_pair]
    assert np.linalg.norm(a.neutral[pair[0]] - a.neutral[pair[1]]) == pytest.approx(130.0)
    assert b.scale == pytest.approx(a.scale / 1.3)


def test_cleaning_reduces_jitter(rng):
    face, neutral = synthetic_face(rng, T=360, amp=5.0)
    r, t = random_motion(rng, 1)
    r, t = np.repeat(r, 360, 0), np.repeat(t, 360, 0)
    rec = move(r, t, face) + rng.normal(0.0, 0.3, face.shape)
    res = clean_markers(rec, neutral, ROLES)
    keep = [LABELS.index(n) for n in res.labels]
    d = truth_errors(res.markers, face[:, keep], res.filled, clean_neutral=res.neutral,
                     truth_neutral=neutral[keep])
    assert d["overall"]["rms_mm"] < 0.5 * 0.3 * np.sqrt(3)  # at least halves the raw jitter
    assert d["inside_gaps"]["n"] == 0 and np.isnan(d["inside_gaps"]["rms_mm"])


# ------------------------------------------------------------------------------- Eq. 1 and 2


def lsp_and_vdisp(rng, sizes=(300, 250, 400), d=30):
    w = rng.normal(size=(18, d))
    lat = rng.normal(size=(5, d))
    lsp, vd = [], []
    for n in sizes:
        a = rng.uniform(0, np.pi, (n, 17))
        lsp.append(a)
        vd.append(np.hstack([a, np.ones((n, 1))]) @ w + rng.normal(size=(n, 5)) @ lat
                  + 0.01 * rng.normal(size=(n, d)))
    return lsp, vd


def test_w_lms_equals_lstsq_on_the_first_frames(rng):
    lsp, vd = lsp_and_vdisp(rng)
    tr = OpticalTransform().fit(lsp, vd, lms_seconds=4.0)  # 480 frames: spans 2 utterances
    a, v = np.vstack(lsp)[:480], np.vstack(vd)[:480]
    ref = np.linalg.lstsq(np.hstack([a, np.ones((480, 1))]), v, rcond=None)[0]
    assert tr.n_lms_frames_ == 480 and tr.n_frames_ == 950
    assert np.allclose(tr.w_lms_, ref, atol=1e-10)
    full = OpticalTransform().fit(lsp, vd, lms_seconds=None)
    assert full.n_lms_frames_ == 950
    assert 0.0 < full.explained_variance_lms < 1.0


def test_eq2_inverts_eq1_with_all_components(rng):
    lsp, vd = lsp_and_vdisp(rng)
    tr = OpticalTransform().fit(lsp, vd, n_components=30)
    for a, v in zip(lsp, vd, strict=True):
        assert np.abs(tr.inverse(a, tr.transform(a, v)) - v).max() < 1e-9


def test_pca_inverse_forward_is_identity_on_the_kept_subspace(rng):
    lsp, vd = lsp_and_vdisp(rng)
    tr = OpticalTransform().fit(lsp, vd, variance=0.99)
    assert tr.n_components == tr.n_components_for(0.99) == 5  # the 5 latent factors
    z = rng.normal(size=(50, tr.n_components))
    a = lsp[0][:50]
    v = tr.inverse(a, z)
    assert np.abs(tr.transform(a, v) - z).max() < 1e-9
    assert np.allclose(tr.components_ @ tr.components_.T, np.eye(tr.n_components))


def test_save_load_roundtrip_and_corruption(rng, tmp_path):
    lsp, vd = lsp_and_vdisp(rng)
    tr = OpticalTransform(labels=[f"m{i}" for i in range(10)], config=OpticalConfig()).fit(
        lsp, vd, n_components=8)
    path = tr.save(tmp_path / "optical.npz")
    back = OpticalTransform.load(path)
    assert back.labels == tr.labels and back.config == tr.config
    assert back.n_components == 8 and back.n_components_for(0.99) == tr.n_components_for(0.99)
    assert np.array_equal(back.transform(lsp[1], vd[1]), tr.transform(lsp[1], vd[1]))
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(blob))
    with pytest.raises(ModelFormatError):
        OpticalTransform.load(bad)


def test_transform_errors(rng):
    lsp, vd = lsp_and_vdisp(rng)
    with pytest.raises(NotFittedError):
        OpticalTransform().transform(lsp[0], vd[0])
    with pytest.raises(ParameterError, match="not both"):
        OpticalTransform().fit(lsp, vd, n_components=3, variance=0.9)
    with pytest.raises(ParameterError, match="equal T"):
        OpticalTransform().fit([lsp[0]], [vd[1]])


# ------------------------------------------------------------------------------- bad input


def test_nan_only_marker_names_the_marker_and_file(rng):
    face, neutral = synthetic_face(rng)
    face[:, LABELS.index("CH")] = np.nan
    with pytest.raises(DataError, match=r"^utt7\.c3d: marker 'CH' is missing in every frame$"):
        clean_markers(face, neutral, ROLES, source="utt7.c3d")


def test_reference_missing_for_the_whole_utterance(rng):
    face, neutral = synthetic_face(rng)
    face[:, LABELS.index("ZYL")] = np.nan
    with pytest.raises(DataError, match="'ZYL'"):
        clean_markers(face, neutral, ROLES)


def test_too_few_frames(rng):
    face, neutral = synthetic_face(rng, T=5)
    with pytest.raises(DataError, match="only 5 marker frames"):
        clean_markers(face, neutral, ROLES, source="short.c3d")


def test_bad_neutral_is_named(rng):
    face, neutral = synthetic_face(rng)
    neutral[2] = np.nan
    with pytest.raises(DataError, match=r"u\.c3d \(neutral\): neutral marker 'LCL'"):
        clean_markers(face, neutral, ROLES, source="u.c3d")


def test_roles_validation():
    with pytest.raises(ParameterError, match="at least 3"):
        MarkerRoles(labels=LABELS, head_reference=("NR", "FH"), nose_ridge="NR",
                    head_size_pair=("ZYL", "ZYR"))
    with pytest.raises(DataError, match=r"corpus\.toml: marker roles: .*'XX'"):
        MarkerRoles.from_mapping({"labels": list(LABELS), "head_reference": ["NR", "FH", "XX"],
                                  "nose_ridge": "NR", "head_size_pair": ["ZYL", "ZYR"]},
                                 source="corpus.toml")
    with pytest.raises(DataError, match="missing key 'head_size_pair'"):
        MarkerRoles.from_mapping({"labels": list(LABELS), "head_reference": ["NR", "FH", "ZYL"]})
    with pytest.raises(ParameterError, match="lowpass_hz"):
        OpticalConfig(lowpass_hz=70.0)


# ------------------------------------------------------------------------------- sample corpus

from corpus_helpers import BUILTIN as SAMPLE  # noqa: E402  (the built-in corpus, or $TALKFACE_TEST_CORPUS)


def read_c3d(path: Path) -> tuple[np.ndarray, list[str]]:
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(path))
    return (c["data"]["points"][:3].transpose(2, 1, 0).astype(np.float64),
            list(c["parameters"]["POINT"]["LABELS"]["value"]))


@pytest.mark.skipif(not (SAMPLE / "corpus.toml").exists(), reason="built-in corpus absent")
def test_sample_corpus_matches_the_clean_truth():
    toml = tomllib.loads((SAMPLE / "corpus.toml").read_text())
    neutral, labels = read_c3d(SAMPLE / "neutral.c3d")
    truth_neutral, _ = read_c3d(SAMPLE / "truth" / "neutral.c3d")
    roles = MarkerRoles.from_mapping(toml["markers"], labels=labels)
    dist, gaps = [], []
    for path in sorted(SAMPLE.glob("utt*.c3d"))[::10]:  # 32 utterances spread over the corpus
        rec, _ = read_c3d(path)
        truth, _ = read_c3d(SAMPLE / "truth" / path.name)
        res = clean_markers(rec, neutral, roles, source=path)
        keep = [labels.index(n) for n in res.labels]
        err = truth_errors(res.markers, truth[:, keep], res.filled, clean_neutral=res.neutral,
                           truth_neutral=truth_neutral[0, keep])
        assert err["outside_gaps"]["rms_mm"] < 0.3, path.name
        dist.append(marker_errors(res.markers, truth[:, keep], clean_neutral=res.neutral,
                                  truth_neutral=truth_neutral[0, keep]))
        gaps.append(res.filled)
    d, g = np.concatenate(dist), np.concatenate(gaps)
    assert np.sqrt(np.mean(d[~g] ** 2)) < 0.2  # the acceptance
    assert np.sqrt(np.mean(d[g] ** 2)) < 1.0


def test_gap_rank_choice_equals_one_least_squares_fit_per_rank(rng):
    """The closed-form cross-validated rank (orthogonal scores) against lstsq rank by rank."""
    from talkface.features.optical import gaps

    def by_lstsq(x, y, max_rank, n_folds=5):
        n = len(x)
        top = max(1, min(max_rank, x.shape[1], (n * (n_folds - 1)) // n_folds - 2))
        err = np.zeros(top)
        for fold in np.array_split(np.arange(n), n_folds):
            train = np.ones(n, dtype=bool)
            train[fold] = False
            mu = x[train].mean(axis=0)
            vt = gaps._principal_axes(x[train] - mu)
            ztr, zte = (x[train] - mu) @ vt[:top].T, (x[fold] - mu) @ vt[:top].T
            for k in range(1, top + 1):
                a = np.hstack([ztr[:, :k], np.ones((len(ztr), 1))])
                coef = np.linalg.lstsq(a, y[train], rcond=None)[0]
                pred = np.hstack([zte[:, :k], np.ones((len(zte), 1))]) @ coef
                err[k - 1] += float(np.sum((pred - y[fold]) ** 2))
        return int(np.argmin(err) + 1)

    chosen = []
    for trial in range(60):
        n, d = int(rng.integers(12, 300)), int(rng.integers(3, 45))
        latent = rng.normal(size=(n, 4))
        x = latent @ rng.normal(size=(4, d)) + rng.normal(size=(n, d)) * rng.uniform(0.01, 1.0)
        if trial % 10 == 0:
            x[:, 0] = 3.0  # a coordinate without variance
        y = 2.0 * latent[:, :3] + 0.1 * rng.normal(size=(n, 3))
        k = gaps._choose_rank(x, y, 30)
        assert k == by_lstsq(x, y, 30)
        chosen.append(k)
    assert len(set(chosen)) > 3  # the ranks really vary


# ---------------------------------------------------------------- the cleaning's speed-ups


def _smooth_pose_by_parts(rotation, translation, cutoff_hz, centre):
    """The earlier smooth_pose: the rotations and the moved centre filtered in two calls."""
    from talkface.geometry import nearest_rotation

    moved = translation + rotation @ centre
    r = lowpass(rotation.reshape(-1, 9), cutoff_hz, 120.0, 4).reshape(-1, 3, 3)
    m = lowpass(moved, cutoff_hz, 120.0, 4)
    r = nearest_rotation(r)
    return r, m - r @ centre


def test_smooth_pose_in_one_filter_call_equals_the_two_calls(rng):
    t = np.arange(300) / 120.0
    angles = 0.1 * np.sin(2 * np.pi * rng.uniform(0.2, 3.0, 3) * t[:, None]) + rng.normal(
        0, 0.01, (300, 3))
    r = Rotation.from_rotvec(angles).as_matrix()
    trans = rng.normal(0.0, 3.0, (300, 3)) + np.array([900.0, -400.0, 1500.0])
    centre = np.array([10.0, -20.0, 30.0])
    r_ref, t_ref = _smooth_pose_by_parts(r, trans, 4.0, centre)
    r_new, t_new = smooth_pose(r, trans, 4.0, centre=centre)
    assert np.abs(r_new - r_ref).max() <= 1e-15
    assert np.abs(t_new - t_ref).max() <= 1e-12


def test_the_neutral_face_is_computed_once_per_take(rng, monkeypatch):
    from talkface.features.optical import clean, head

    face, neutral = synthetic_face(rng)
    r, t = random_motion(rng, 20)
    take = move(r, t, np.repeat(neutral[None], 20, axis=0)) + rng.normal(0, 0.1, (20, 15, 3))
    take[3:6, LABELS.index("UL")] = np.nan  # the take's own gap fill runs too
    rec = move(*random_motion(rng, len(face)), face)
    calls = []
    monkeypatch.setattr(clean, "neutral_frame",
                        lambda *a, **k: calls.append(1) or head.neutral_frame(*a, **k))
    monkeypatch.setattr(clean, "_NEUTRAL_FACES", type(clean._NEUTRAL_FACES)())
    first = clean_markers(rec, take, ROLES)
    again = clean_markers(rec[:100], take.copy(), ROLES)  # the same take, another array
    assert len(calls) == 1
    # what the cleaning would give with the neutral face computed afresh (no memory)
    fresh = head.neutral_frame(take, ROLES)
    face_used = clean._NEUTRAL_FACES[next(iter(clean._NEUTRAL_FACES))]
    np.testing.assert_array_equal(face_used, fresh)
    assert not face_used.flags.writeable
    np.testing.assert_array_equal(again.markers, clean_markers(rec[:100], take, ROLES).markers)
    np.testing.assert_array_equal(first.neutral, again.neutral)
    # the same array edited in place is another take: its own face, not the remembered one
    take[:, LABELS.index("LL")] += 2.0
    moved = clean_markers(rec, take, ROLES)
    assert len(calls) == 2
    keep = [LABELS.index(n) for n in moved.labels]
    np.testing.assert_array_equal(moved.neutral, head.neutral_frame(take, ROLES)[keep])
    assert np.abs(moved.neutral - first.neutral).max() > 0.1  # the edit matters
    # a bad take is not remembered: every call names its own file
    take[:, LABELS.index("CH")] = np.nan
    for name in ("a.c3d", "b.c3d"):
        with pytest.raises(DataError, match=rf"{name} \(neutral\)"):
            clean_markers(rec, take, ROLES, source=name)


def _spatial_denoise_by_svd(smooth, residual, cutoff_hz):
    """The earlier spatial_denoise: an SVD of the (T, 3M) data."""
    from talkface.features.optical.noise import _noise_gains

    T = len(smooth)
    y = smooth.reshape(T, -1)
    passed, removed = _noise_gains(cutoff_hz, 120.0, 4)
    sigma2 = float(np.mean(residual**2)) / removed * passed
    mu = y.mean(axis=0)
    u, s, vt = np.linalg.svd(y - mu, full_matrices=False)
    lam = s**2 / max(T - 1, 1)
    gain = np.clip(1.0 - sigma2 / np.maximum(lam, np.finfo(float).tiny), 0.0, 1.0)
    return (mu + (u * (s * gain)) @ vt).reshape(smooth.shape)


@pytest.mark.parametrize("T", [300, 40, 12])  # more frames than coordinates, and fewer
def test_spatial_denoise_by_the_scatter_equals_the_svd(rng, T):
    face, _ = synthetic_face(rng, T=T)
    noisy = face + rng.normal(0.0, 0.3, face.shape) + [0.0, 0.0, 1400.0]  # a far lab origin
    smooth = lowpass(noisy, 15.0)
    ref = _spatial_denoise_by_svd(smooth, noisy - smooth, 15.0)
    got = spatial_denoise(smooth, noisy - smooth, 15.0)
    assert np.abs(got - ref).max() < 1e-10
    assert np.abs(got - smooth).max() > 1e-3  # it did shrink something
