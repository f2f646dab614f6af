"""What a basis's one-robot controller path is held to against its batched path
(test/unit/core/test_structured_basis.py, test_regressor_basis.py): over 30 samples of
adaptation from three different states, each of three one-robot controllers gives the
effort (and weight norms) of its row of one batched controller to 1e-12, and ends with the
row's weights, which adaptation has moved off zero."""

import numpy as np

from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.kinematics import RRPKinematics

KIN = RRPKinematics()
X0 = np.array([[0.1, 0.8, 0.2], [-0.05, 0.6, -0.4], [0.0, -0.7, 0.5]])
REF = (X0[0] + [0.0, 0.02, 0.0], [0.0, 0.3, 0.1], [0.0, 0.0, 1.0])


def one_equals_batched(params, seed: int, norms: bool = True) -> IblfController:
    """Run the comparison above; the batched controller, for checks of its own."""
    one = [IblfController(params) for _ in range(3)]
    many = IblfController(params, batch=3)
    rng = np.random.default_rng(seed)
    for k in range(30):
        q = KIN.ik(X0 + 0.01 * np.sin(0.1 * k))
        dq = rng.normal(size=(3, 3)) * 0.1
        tau_b, d_b = many.step(q, dq, *REF, 0.001 if k else 0.0)
        for i, c in enumerate(one):
            tau, d = c.step(q[i], dq[i], *REF, 0.001 if k else 0.0)
            np.testing.assert_allclose(tau, tau_b[i], rtol=1e-12, atol=1e-12)
            if norms:
                np.testing.assert_allclose(d.weight_norms[0], d_b.weight_norms[i],
                                           rtol=1e-12)
    for i, c in enumerate(one):
        assert np.abs(c.state.W[0]).max() > 0.0
        np.testing.assert_allclose(c.state.W[0], many.state.W[i], rtol=0, atol=1e-12)
    return many
