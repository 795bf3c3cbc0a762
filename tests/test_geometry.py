import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uscenes_tools.geometry import (
    flu_reference_rotation,
    invert_transform,
    make_transform,
    rpy_to_quat,
    split_transform,
    transform_points,
)


def test_make_split_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = Rotation.random(random_state=rng).as_quat()
        t = rng.normal(size=3)
        t2, q2 = split_transform(make_transform(t, q))
        np.testing.assert_allclose(t2, t)
        assert q2[3] >= 0
        np.testing.assert_allclose(np.abs(q2 @ q), 1.0, atol=1e-12)


def test_invert_and_compose():
    T = make_transform([1.0, -2.0, 0.5], rpy_to_quat(0.3, -0.2, 1.1))
    np.testing.assert_allclose(T @ invert_transform(T), np.eye(4), atol=1e-12)


def test_transform_points_keeps_dtype_and_applies_rotation_then_translation():
    T = make_transform([1.0, 0.0, 0.0], rpy_to_quat(0, 0, np.pi / 2))
    p = np.array([[1.0, 0.0, 0.0]], dtype=np.float32)
    out = transform_points(T, p)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[1.0, 1.0, 0.0]], atol=1e-6)


def test_flu_reference_for_water_linked_mount():
    # base_link (FLU) -> sonar_link (x forward, y right, z down): 180 deg roll.
    T_base_sonar = make_transform([0.3, 0.0, -0.1], rpy_to_quat(np.pi, 0, 0))
    T_sonar_ref = flu_reference_rotation(T_base_sonar)
    T_base_ref = T_base_sonar @ T_sonar_ref
    np.testing.assert_allclose(T_base_ref[:3, :3], np.eye(3), atol=1e-12)
    # a point 2 m ahead and 1 m to the right in driver axes is at y = -1 in the reference frame
    p_sonar = np.array([[2.0, 1.0, 0.5]])
    np.testing.assert_allclose(transform_points(invert_transform(T_sonar_ref), p_sonar), [[2.0, -1.0, -0.5]])


@pytest.mark.parametrize("pitch", [0.0, 0.2, -0.3])
def test_flu_reference_is_identity_for_flu_sensor(pitch):
    T_base_sensor = make_transform([0, 0, 0], rpy_to_quat(0, pitch, 0))
    np.testing.assert_allclose(flu_reference_rotation(T_base_sensor), np.eye(4))


def test_split_transforms_equals_split_transform_per_matrix():
    from uscenes_tools.geometry import split_transform, split_transforms

    Ts = np.tile(np.eye(4), (50, 1, 1))
    Ts[:, :3, :3] = Rotation.random(50, random_state=3).as_matrix()
    Ts[:, :3, 3] = np.random.default_rng(3).normal(size=(50, 3))
    translations, quaternions = split_transforms(Ts)
    for T, t, q in zip(Ts, translations, quaternions, strict=True):
        t1, q1 = split_transform(T)
        assert np.array_equal(t, t1) and np.array_equal(q, q1) and q[3] >= 0
