"""The shared SO(3) helpers against scipy and finite differences."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.geometry.so3 import exp_so3, jl_so3, log_so3, right_jacobian, right_jacobian_inv, skew


def test_exp_log_match_scipy_batched():
    phi = np.random.default_rng(0).normal(scale=1.0, size=(20, 3))
    np.testing.assert_allclose(exp_so3(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(log_so3(exp_so3(phi)), phi, atol=1e-10)
    a, b = phi[0], phi[1]
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-12)


def test_jacobians_by_finite_differences():
    rng = np.random.default_rng(1)
    for phi in (rng.normal(size=3), np.array([1e-9, -2e-9, 0.0]), np.array([0.0, 0.0, 2.9])):
        Jr, Jl = right_jacobian(phi), jl_so3(phi)
        num_r, num_l = np.zeros((3, 3)), np.zeros((3, 3))
        eps = 1e-6
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            # Exp(phi + d) = Exp(phi) Exp(Jr d) = Exp(Jl d) Exp(phi)
            num_r[:, k] = log_so3(exp_so3(phi).T @ exp_so3(phi + d)) / eps
            num_l[:, k] = log_so3(exp_so3(phi + d) @ exp_so3(phi).T) / eps
        np.testing.assert_allclose(Jr, num_r, atol=1e-5)
        np.testing.assert_allclose(Jl, num_l, atol=1e-5)
        np.testing.assert_allclose(right_jacobian_inv(phi) @ Jr, np.eye(3), atol=1e-9)
