import numpy as np
import pytest
import pybullet as pb
import torch
from scipy.spatial.transform import Rotation

from el3dd_core.geometry import rotations as R

rng = np.random.default_rng(0)
EULERS = rng.uniform([-np.pi, -np.pi / 2 + 0.05, -np.pi], [np.pi, np.pi / 2 - 0.05, np.pi], size=(64, 3))


def test_euler_is_pybullets_convention():
    for e in EULERS[:16]:
        q = np.array(pb.getQuaternionFromEuler(e.tolist()))  # xyzw
        m = np.array(pb.getMatrixFromQuaternion(q.tolist())).reshape(3, 3)
        np.testing.assert_allclose(R.euler_to_matrix(e), m, atol=1e-9)
        np.testing.assert_allclose(R.quat_to_matrix(q), m, atol=1e-9)
        np.testing.assert_allclose(R.matrix_to_euler(m), np.array(pb.getEulerFromQuaternion(q.tolist())), atol=1e-7)


def test_quaternions_are_xyzw():
    q = R.matrix_to_quat(R.euler_to_matrix(np.array([0.0, 0.0, np.pi / 2])))
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-9)  # w last


def test_6d_round_trips():
    m = R.euler_to_matrix(EULERS)
    six = R.matrix_to_6d(m)
    assert six.shape == (64, 6)
    np.testing.assert_allclose(six[:, :3], m[:, :, 0])  # first column first
    np.testing.assert_allclose(R.sixd_to_matrix(six), m, atol=1e-12)
    np.testing.assert_allclose(R.matrix_to_euler(R.sixd_to_matrix(R.euler_to_6d(EULERS))), EULERS, atol=1e-9)
    q = Rotation.from_matrix(m).as_quat()
    np.testing.assert_allclose(R.matrix_to_quat(R.sixd_to_matrix(six)) * np.sign(q[:, 3:]) * np.sign(R.matrix_to_quat(m)[:, 3:]), q, atol=1e-9)


def test_6d_torch_matches_numpy_and_orthonormalises():
    m = R.euler_to_matrix(EULERS)
    noisy = R.matrix_to_6d(m) + rng.normal(0, 0.05, (64, 6))
    got = R.sixd_to_matrix(torch.from_numpy(noisy)).numpy()
    np.testing.assert_allclose(got, R.sixd_to_matrix(noisy), atol=1e-12)
    np.testing.assert_allclose(got @ np.swapaxes(got, 1, 2), np.broadcast_to(np.eye(3), (64, 3, 3)), atol=1e-12)
    assert np.all(np.linalg.det(got) > 0)
    assert np.max(R.rotation_angle_deg(got, m)) < 15  # noise of 0.05 per component


def test_wrap_angle():
    np.testing.assert_allclose(R.wrap_angle(np.array([np.pi + 0.1, -np.pi - 0.1, 0.3])), [-np.pi + 0.1, np.pi - 0.1, 0.3])


@pytest.mark.parametrize("sixd", [[-1, -1, -1, 1, 1, 1], [1, 1, 1, 2, 2, 2], [0, 0, 0, 0, 1, 0], [0, 0, 1, 0, 0, 0],
                                  [0.3, 0, 0, 0.3 + 1e-12, 0, 0]])
def test_degenerate_6d_still_gives_a_rotation(sixd):
    """Bug: a clipped diffusion sample (-1,-1,-1, 1,1,1) gave a singular matrix and crashed inference."""
    import torch

    from el3dd_core.geometry.rotations import sixd_to_matrix

    for m in (sixd_to_matrix(np.array(sixd, dtype=float)), sixd_to_matrix(torch.tensor(sixd, dtype=torch.float64)).numpy()):
        assert np.allclose(m @ m.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(m), 1.0)
