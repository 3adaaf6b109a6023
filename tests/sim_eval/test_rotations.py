"""The numpy quaternion helper against Drake."""

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RotationMatrix

from sim_eval.rotations import quat_to_matrix


def test_quat_to_matrix_matches_drake_for_random_quaternions():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        ref = RotationMatrix(Quaternion(q / np.linalg.norm(q))).matrix()
        np.testing.assert_allclose(quat_to_matrix(q), ref, atol=1e-12)
        np.testing.assert_allclose(quat_to_matrix(3.7 * q), ref, atol=1e-12)  # normalized here
        np.testing.assert_allclose(quat_to_matrix(-q), ref, atol=1e-12)  # q and -q: the same rotation
    np.testing.assert_array_equal(quat_to_matrix(np.array([1.0, 0, 0, 0])), np.eye(3))
