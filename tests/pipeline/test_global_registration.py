"""Global registration: the Kabsch fit, mutual matches and RANSAC on known answers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from nicepipe.pipeline.global_registration import GlobalSettings, feature_matches, ransac, rigid_fit


def _transform(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return Rotation.random(random_state=seed).as_matrix(), rng.uniform(-2, 2, 3)


def test_rigid_fit_recovers_rotation_and_translation_in_a_batch():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, size=(4, 10, 3))
    truths = [_transform(s) for s in range(4)]
    q = np.stack([p[i] @ r.T + t for i, (r, t) in enumerate(truths)])
    r, t = rigid_fit(p, q)
    for i, (rt, tt) in enumerate(truths):
        assert np.allclose(r[i], rt, atol=1e-9) and np.allclose(t[i], tt, atol=1e-9)
        assert np.linalg.det(r[i]) > 0  # a rotation, never a reflection


def test_feature_matches_are_mutual_nearest_descriptors():
    rng = np.random.default_rng(1)
    target = rng.normal(size=(50, 33))
    order = rng.permutation(50)
    source = target[order] + rng.normal(scale=1e-3, size=(50, 33))
    extra = np.vstack([source, target[order[0]] + 0.5])  # a worse match for target order[0]
    matches = feature_matches(extra, target)
    assert len(matches) == 50 and (matches[:, 1] == order[matches[:, 0]]).all()


def test_ransac_finds_the_pose_among_mostly_wrong_matches_and_is_deterministic():
    rng = np.random.default_rng(2)
    source = rng.uniform(-2, 2, size=(400, 3))
    r, t = _transform(3)
    target = source @ r.T + t + rng.normal(scale=0.005, size=source.shape)
    right = np.stack([np.arange(80), np.arange(80)], axis=1)
    wrong = np.stack([np.arange(80, 400), rng.permutation(np.arange(80, 400))], axis=1)  # 80 % outliers
    matches = np.vstack([right, wrong])
    settings = GlobalSettings(hypotheses=4000, batch=1000)
    found = ransac(source, target, matches, settings)
    assert found and found[0].inliers >= 75
    assert np.allclose(found[0].pose[:3, :3], r, atol=1e-2) and np.allclose(found[0].pose[:3, 3], t, atol=1e-2)
    assert found[0].pose.tobytes() == ransac(source, target, matches, settings)[0].pose.tobytes()
    assert ransac(source, target, matches[:2], settings) == []
