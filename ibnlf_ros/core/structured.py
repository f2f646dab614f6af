"""A structured basis S(Z) that covers the arm's state space (issue 18; docs/derivations.md).

The paper's NN stands in for F*(Z) = M_x(x) dalpha + C_x(x, dx) alpha + G_x(x) + F_x, the task-
space dynamics along the virtual control ((21), with C_x alpha: (D2) of docs/derivations.md).
F* is linear in dalpha and in alpha, C_x(x, dx) is linear in dx, and G_x depends on x only:
the structure of Ge, Hang and Woon (IEEE TIE 44 (1997) 746-752) in task space and of Ge, Lee
and Harris (1998) in joint space. So one low-dimensional lattice over the position suffices:

    S(Z) = g(x) (x) v(Z),    (l = P * m entries: every lattice node times every factor)
    v = [1, dalpha / a_s, vec(dx alpha^T) / v_s^2, dx / v_s, tanh(dq / eps_f)],

- g(x) (P,): normalised Gaussians on a lattice of n1 x n2 x n3 nodes (``nn.lattice``) over
  [lattice_low, lattice_high] (``nn.lattice_low``/``high``, box coordinates x - c), the
  standard deviation ``nn.lattice_width`` lattice spacings on each axis. The Gaussians are
  separable and normalised per axis, g_abc = g1_a g2_b g3_c with sum_a g1_a = 1, so g is a
  partition of unity (sum_p g_p = 1: a constant is represented exactly) and only 3 short
  1-D exponentials are evaluated;
- 1: G_x(x) (and any other position-only force); dalpha (3): the columns of M_x(x);
  dx alpha^T (9): the entries c_ijk(x) of C_x(x, dx) alpha = sum_jk c_ijk dx_j alpha_k;
  dx (3): viscous friction J^-T f_v J^-1 dx; tanh(dq / eps_f) (n, one per joint): Coulomb
  friction, which acts per joint, J^-T f_c sign(dq), with the measured joint velocities
  (the controller measures them; the kinematics are known, the dynamics are not).
  a_s (``nn.acceleration_scale``) and v_s (``nn.velocity_scale``) keep the factors O(1);
  ``nn.factor_limit`` > 0 clips each factor to +-limit (0: no clip), so S is bounded for any
  state and a large transient (a start far from the reference) cannot drive the weights with
  huge products dx alpha^T; within the limit the factors are the linear ones above.

m = 1 + 3 + 9 + 3 + n. Weights enter linearly and S is bounded on the compact set of the
closed loop (x in the box, bounded velocities), so the laws (22)-(23) apply as they are
((D4)-(D5) of docs/derivations.md). The same S serves every task axis, each with its own
weights, as in the paper.

Evaluation. Each axis's Gaussians are normalised as exp(-(u_c^2 - min_c u_c^2)) / sum, u_c =
(x_i - c) / (width spacing): the common factor exp(-min u^2) cancels, so this is the same g
(to rounding) and it stays finite however far x is from the lattice. ``direct`` is the
formula as written, vectorised over any leading shape (the batched path of many robots);
one robot (Z of shape (12,) or (1, 12)) takes ``__call__``'s scalar path: the 3 short axes
and the m factors on floats, then S as the outer product (g1 g2) (x) (g3 v), two numpy calls
instead of a few dozen (the controller node's step); the two agree to rounding
(test_structured_basis).
``layout()`` gives the constants of the evaluation to a compiled engine (engine.c's
``StructuredLayout``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ['StructuredBasis', 'StructuredLayout', 'FACTORS']

# the factors v(Z) multiplying each lattice node, without the n friction factors
FACTORS = ('1', 'dalpha1', 'dalpha2', 'dalpha3',
           *(f'dx{j}*alpha{k}' for j in (1, 2, 3) for k in (1, 2, 3)),
           'dx1', 'dx2', 'dx3')


class StructuredLayout(NamedTuple):
    """The constants S(Z, dq) is evaluated with (``StructuredBasis.layout()``): what a compiled
    engine reads. Axis i's Gaussians are exp(-((x_i - centres[i]) * inv_width[i])^2),
    normalised over that axis; the factors are v of the module docstring, scaled by
    ``inv_acceleration`` (1 / a_s), ``inv_velocity`` (1 / v_s) and ``inv_friction`` (1 /
    eps_f) and clipped to +-``factor_limit`` (0: no clip). Node (a, b, c) times factor k is
    entry ((a n2 + b) n3 + c) m + k of S."""
    lattice: tuple[int, int, int]           # nodes per position axis (n1, n2, n3)
    centres: tuple[np.ndarray, np.ndarray, np.ndarray]   # (n_i,) per axis [m], x - c
    inv_width: np.ndarray                   # (3,) 1 / (width spacing) [1/m]; 0: one node
    inv_acceleration: float
    inv_velocity: float
    inv_friction: float
    factor_limit: float
    n_joints: int
    factors: int                            # m = 16 + n_joints
    size: int                               # l = n1 n2 n3 m


class StructuredBasis:
    """S(Z, dq) for Z (..., 12) = [x, dx, alpha, dalpha] and dq (..., n): shape (..., l)."""

    needs_dq = True

    def __init__(self, params, n_joints: int = 3) -> None:
        self.params = params
        self.n_joints = int(n_joints)
        counts = [int(c) for c in params.lattice]
        low, high = params.lattice_low, params.lattice_high
        self.axes = []            # (centres (n_i,), 1 / (width * spacing)) per position axis
        for i, n in enumerate(counts):
            if n == 1:
                self.axes.append((np.array([0.5 * (low[i] + high[i])]), 0.0))
            else:
                c = np.linspace(low[i], high[i], n)
                self.axes.append((c, 1.0 / (params.lattice_width * (c[1] - c[0]))))
        self.lattice_nodes = int(np.prod(counts))
        self.factors = len(FACTORS) + self.n_joints
        self.size = self.lattice_nodes * self.factors
        self._inv_a = 1.0 / params.acceleration_scale
        self._inv_v = 1.0 / params.velocity_scale
        self._inv_f = 1.0 / params.friction_width
        self._limit = params.factor_limit
        self._axes_lists = [(c.tolist(), float(k)) for c, k in self.axes]   # the scalar path

    @property
    def nodes(self) -> int:
        return self.size

    def layout(self) -> StructuredLayout:
        """The constants of the evaluation (copies: a reader may keep them)."""
        return StructuredLayout(
            tuple(int(c.size) for c, _ in self.axes),
            tuple(np.ascontiguousarray(c, dtype=float).copy() for c, _ in self.axes),
            np.array([k for _, k in self.axes], dtype=float), self._inv_a, self._inv_v,
            self._inv_f, float(self._limit), self.n_joints, self.factors, self.size)

    def position(self, x: np.ndarray) -> np.ndarray:
        """g(x): (..., P), the normalised Gaussians; node (a, b, c) at index a n2 n3 + b n3 + c."""
        g = None
        for i, (c, k) in enumerate(self.axes):
            u2 = np.square((x[..., i, None] - c) * k)
            e = np.exp(-(u2 - np.min(u2, axis=-1, keepdims=True)))   # the largest is 1
            e = e / np.sum(e, axis=-1, keepdims=True)
            g = e if g is None else (g[..., :, None] * e[..., None, :]).reshape(
                *e.shape[:-1], -1)
        return g

    def factor_vector(self, Z: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """v(Z, dq): (..., m)."""
        dx, alpha, dalpha = Z[..., 3:6], Z[..., 6:9], Z[..., 9:12]
        prod = (dx[..., :, None] * alpha[..., None, :]).reshape(*dx.shape[:-1], 9)
        one = np.ones(dx.shape[:-1] + (1,))
        v = np.concatenate([one, dalpha * self._inv_a, prod * (self._inv_v * self._inv_v),
                            dx * self._inv_v, np.tanh(dq * self._inv_f)], axis=-1)
        if self._limit > 0.0:       # bounded everywhere: large transients do not drive (22)
            np.clip(v, -self._limit, self._limit, out=v)
        return v

    def direct(self, Z: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """S = g(x) (x) v(Z, dq) for Z (..., 12), dq (..., n), vectorised: (..., l)."""
        Z = np.asarray(Z, dtype=float)
        dq = np.broadcast_to(np.asarray(dq, dtype=float), Z.shape[:-1] + (self.n_joints,))
        g = self.position(Z[..., 0:3])
        v = self.factor_vector(Z, dq)
        return (g[..., :, None] * v[..., None, :]).reshape(*Z.shape[:-1], self.size)

    def __call__(self, Z: np.ndarray, dq: np.ndarray | None = None) -> np.ndarray:
        if dq is None:
            raise ValueError('the structured basis needs the joint velocities dq (its '
                             'Coulomb friction factors)')
        Z = np.asarray(Z, dtype=float)
        dq = np.asarray(dq, dtype=float)
        if Z.shape in ((12,), (1, 12)) and dq.shape in ((self.n_joints,),
                                                        Z.shape[:-1] + (self.n_joints,)):
            S = self.one(Z.ravel().tolist(), dq.ravel().tolist())
            return S if Z.ndim == 1 else S[None]
        return self.direct(Z, dq)

    def one(self, z: list, dq: list) -> np.ndarray:
        """S (l,) of one robot from Z (12 floats) and dq (n floats), unchecked (the
        controller's step has them as floats already): ``direct``'s expressions on floats,
        up to the outer product."""
        exp = math.exp
        gs = []
        for (c, k), xi in zip(self._axes_lists, z):
            u2 = [((xi - ci) * k) ** 2 for ci in c]
            lo = min(u2)
            e = [exp(lo - u) for u in u2]       # = exp(-(u - lo)) exactly
            s = sum(e)
            gs.append([ei / s for ei in e])
        ia, iv = self._inv_a, self._inv_v
        ivv = iv * iv
        dx, al = z[3:6], z[6:9]
        v = [1.0, *(d * ia for d in z[9:12]), *((d * a) * ivv for d in dx for a in al),
             *(d * iv for d in dx), *(math.tanh(w * self._inv_f) for w in dq)]
        lim = self._limit
        if lim > 0.0 and (max(v) > lim or min(v) < -lim):
            v = [min(max(f, -lim), lim) for f in v]
        # node (a, b, c) x factor k at ((a n2 + b) n3 + c) m + k: the outer product of
        # g1_a g2_b (n1 n2) with g3_c v_k (n3 m), whose rows are long (n3 m), so numpy's
        # inner loop runs n1 n2 times, not n1 n2 n3 times as for g (x) v with rows of m
        g1, g2, g3 = gs
        mul = np.multiply.outer
        return mul([a * b for a in g1 for b in g2], mul(g3, v)).reshape(self.size)
