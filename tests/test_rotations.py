"""The one module of rotation conversions (inf3dp_ros/rotations.py): orders, hemisphere, batch and single forms."""

import numpy as np
from scipy.spatial.transform import Rotation

from inf3dp_ros import rotations


def test_conversions_agree_with_scipy_in_both_quaternion_orders():
    R = Rotation.random(500, random_state=3).as_matrix()
    # the four branches of the matrix -> quaternion conversion (trace, then each diagonal entry largest)
    R = np.concatenate([R, [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]])
    q = rotations.rot_to_quat(R)  # w, x, y, z
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    assert np.allclose(Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), R, atol=1e-12)
    assert np.allclose(rotations.quat_to_rot(q), R, atol=1e-12)
    assert np.allclose(rotations.quat_to_rot(-3.0 * q.reshape(2, -1, 4)).reshape(-1, 3, 3), R, atol=1e-12)
    xyzw = rotations.rot_to_quat_xyzw(R)
    assert np.allclose(xyzw, q[:, [1, 2, 3, 0]], atol=1e-15)
    one = np.array([rotations.rot_to_quat_xyzw(m) for m in R])  # the single-matrix form of the ROS nodes
    assert one.shape == (len(R), 4) and np.allclose(np.abs((one * xyzw).sum(1)), 1.0, atol=1e-12)
    assert np.all(one[:, 3] >= 0)


def test_shortest_rotation_onto_a_direction():
    d = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [1.0, 2.0, -0.5]])
    q = rotations.quat_z_to(d)  # x, y, z, w
    z = Rotation.from_quat(q).apply([0, 0, 1.0])
    assert np.allclose(z, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-12)
    assert np.allclose(q[0], [0, 0, 0, 1]) and np.allclose(q[2], [1.0, 0, 0, 0])
