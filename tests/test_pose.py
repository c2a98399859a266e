import numpy as np
import pytest

from ksapr.errors import PoseError
from ksapr.pose import (
    Pose,
    convert_camera_axes,
    matrix_to_pose,
    matrix_to_quat,
    normalize_quat,
    pose_to_matrix,
    quat_conjugate,
    quat_multiply,
    quat_to_matrix,
    rotation_error_deg,
    translation_error,
)


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_matrix_quat_roundtrip_random():
    rng = np.random.default_rng(0)
    q = random_quats(rng, 2000)
    r = quat_to_matrix(q)
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    q2 = matrix_to_quat(r)
    assert np.all(q2[:, 0] >= 0)
    assert np.allclose(np.abs(np.sum(q * q2, axis=1)), 1.0, atol=1e-12)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
@pytest.mark.parametrize("angle_deg", [180.0, 179.9999, 0.0, 1e-7, 90.0])
def test_matrix_to_quat_near_180_and_identity(axis, angle_deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    th = np.radians(angle_deg)
    q = np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * a])
    q2 = matrix_to_quat(quat_to_matrix(q))
    assert rotation_error_deg(q, q2) < 1e-5
    assert np.allclose(quat_to_matrix(q2), quat_to_matrix(q), atol=1e-12)


def test_pose_matrix_roundtrip_3x4_and_4x4():
    rng = np.random.default_rng(1)
    t = rng.normal(size=(10, 3))
    q = random_quats(rng, 10)
    m = pose_to_matrix(t, q)
    t2, q2 = matrix_to_pose(m)
    t3, q3 = matrix_to_pose(m[:, :3, :])
    assert np.allclose(t, t2) and np.allclose(t, t3)
    assert np.all(rotation_error_deg(q, q2) < 1e-6) and np.all(rotation_error_deg(q, q3) < 1e-6)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 1, 0, 0]])
def test_normalize_rejects_bad(bad):
    with pytest.raises(PoseError):
        normalize_quat(bad)


def test_shape_errors():
    with pytest.raises(PoseError):
        normalize_quat([1, 0, 0])
    with pytest.raises(PoseError):
        matrix_to_pose(np.eye(3))
    with pytest.raises(PoseError):
        matrix_to_pose(np.full((4, 4), np.nan))


def test_conjugate_inverts():
    rng = np.random.default_rng(2)
    q = random_quats(rng, 50)
    ident = quat_multiply(q, quat_conjugate(q))
    assert np.allclose(np.abs(ident[:, 0]), 1.0)
    r = quat_to_matrix(quat_conjugate(q))
    assert np.allclose(r, np.swapaxes(quat_to_matrix(q), -1, -2))


def test_quat_multiply_matches_matrix_product():
    rng = np.random.default_rng(3)
    a, b = random_quats(rng, 20), random_quats(rng, 20)
    assert np.allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b))


def test_errors():
    q = np.array([1.0, 0, 0, 0])
    q90 = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    assert rotation_error_deg(q, q90) == pytest.approx(90.0)
    assert rotation_error_deg(q, -q) == pytest.approx(0.0)  # sign-invariant
    assert rotation_error_deg(q90, -q90 * 3.0) == pytest.approx(0.0, abs=1e-6)  # normalised
    q180 = np.array([0.0, 1, 0, 0])
    assert rotation_error_deg(q, q180) == pytest.approx(180.0)
    assert translation_error([0, 0, 0], [3, 4, 0]) == pytest.approx(5.0)
    rng = np.random.default_rng(4)
    e = rotation_error_deg(random_quats(rng, 1000), random_quats(rng, 1000))
    assert np.all((e >= 0) & (e <= 180))


def test_camera_axes_conversion_is_involution():
    rng = np.random.default_rng(5)
    q = random_quats(rng, 30)
    cv = convert_camera_axes(q, "opengl", "opencv")
    back = convert_camera_axes(cv, "opencv", "opengl")
    assert np.all(rotation_error_deg(q, back) < 1e-6)
    # The optical axis flips: OpenGL looks down -z, OpenCV down +z; both give the same world ray.
    assert np.allclose(quat_to_matrix(q) @ [0, 0, -1], quat_to_matrix(cv) @ [0, 0, 1])
    with pytest.raises(PoseError):
        convert_camera_axes(q, "opengl", "unity")


def test_pose_dataclass_compose_inverse():
    rng = np.random.default_rng(6)
    a = Pose(rng.normal(size=3), random_quats(rng, 1)[0])
    ident = a @ a.inverse()
    assert np.allclose(ident.matrix(), np.eye(4), atol=1e-12)
