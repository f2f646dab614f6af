"""Gaussian RBF network S(Z) of the paper, with the node layouts users need.

s_j(Z) = exp(-|| w o (Z - mu_j) ||^2 / eta^2), Z = [x, dx, alpha, dalpha] (12,), where o is the
elementwise product and w = ``input_scale`` (``nn.input_scale``) multiplies each input.

Layouts (``centers``):

- ``literal``: all centres at 0, as the paper prints. Every node is then the same node; kept
  because it is what the paper did.
- ``grid``: a tensor grid over the inputs listed in ``grid_inputs``, spanning
  [range_low, range_high]; the other inputs keep centre 0. ``nodes`` must be a perfect power
  of the number of grid inputs.
- ``halton``: a scrambled-free Halton set inside [range_low, range_high] (low discrepancy).
- ``random``: uniform in [range_low, range_high] with ``seed``.

``input_scale`` is a multiplier, not a divisor: 0 removes an input from the distance (every
node ignores it), and a larger value makes each RBF narrower along that input (w_i = 2 halves
its width there). The default 1 leaves Z as it is.

Bases (``basis``): ``rbf`` (the above, the default) or ``structured``, the lattice regressor of
``ibnlf_ros.core.structured`` (issue 18), which reads ``lattice``, ``lattice_low``,
``lattice_high``, ``lattice_width``, ``velocity_scale``, ``acceleration_scale``,
``friction_width`` and ``factor_limit`` and ignores the RBF fields (nodes, centers, width,
input_scale, ranges); or ``regressor``, ``regressor_axes``, ``regressor_shared``, the RRP
arm's rigid-body regressor of ``ibnlf_ros.core.regressor`` (velocity, acceleration and
friction scales, factor limit; needs q and J, built with the kinematics).
``make_basis`` builds any; ``feature_count`` is the length l of S either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .errors import ParameterError
from .validate import axis_vector

__all__ = ['RBFParams', 'RBFNetwork', 'RBFLayout', 'LAYOUTS', 'BASES', 'N_INPUTS', 'make_basis']

N_INPUTS = 12
LAYOUTS = ('literal', 'grid', 'halton', 'random')
BASES = ('rbf', 'structured', 'regressor', 'regressor_axes', 'regressor_shared')
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37)


@dataclass(frozen=True, eq=False)
class RBFParams:
    nodes: int = 512
    centers: str = 'literal'
    width: float = 25.0                      # eta^2
    input_scale: np.ndarray = field(default_factory=lambda: np.ones(N_INPUTS))  # w, multiplies
    range_low: np.ndarray = field(default_factory=lambda: -np.ones(N_INPUTS))
    range_high: np.ndarray = field(default_factory=lambda: np.ones(N_INPUTS))
    grid_inputs: tuple[int, ...] = (0, 1, 2)
    seed: int = 0
    # the structured basis (basis = 'structured'; ibnlf_ros.core.structured)
    basis: str = 'rbf'
    lattice: tuple[int, ...] = (3, 9, 9)     # lattice nodes per position axis
    lattice_low: np.ndarray = field(default_factory=lambda: -np.ones(3))   # [m], x - c
    lattice_high: np.ndarray = field(default_factory=lambda: np.ones(3))
    lattice_width: float = 1.0               # Gaussian std in lattice spacings
    velocity_scale: float = 1.0              # v_s [m/s]
    acceleration_scale: float = 10.0         # a_s [m/s^2]
    friction_width: float = 0.02             # eps_f of tanh(dq / eps_f) [rad/s or m/s]
    factor_limit: float = 0.0                # clip each factor to +-limit; 0: no clip

    def __post_init__(self) -> None:
        self._check_structured()
        if not isinstance(self.nodes, (int, np.integer)) or isinstance(self.nodes, bool) \
                or self.nodes < 1:
            raise ParameterError(f'nn.nodes must be an integer >= 1, got {self.nodes!r}')
        if self.centers not in LAYOUTS:
            raise ParameterError(f'nn.centers must be one of {LAYOUTS}, got {self.centers!r}')
        if not (np.isfinite(self.width) and self.width > 0.0):
            raise ParameterError(f'nn.width (eta^2) must be finite and > 0, got {self.width!r}')
        scale = axis_vector('nn.input_scale', self.input_scale, N_INPUTS)
        if np.any(scale < 0.0):
            raise ParameterError(f'nn.input_scale must be >= 0, got {scale.tolist()}')
        low = axis_vector('nn.range_low', self.range_low, N_INPUTS)
        high = axis_vector('nn.range_high', self.range_high, N_INPUTS)
        if np.any(high < low):
            raise ParameterError(f'nn.range_high must be >= nn.range_low on every input, got '
                                 f'low={low.tolist()} high={high.tolist()}')
        object.__setattr__(self, 'input_scale', scale)
        object.__setattr__(self, 'range_low', low)
        object.__setattr__(self, 'range_high', high)
        gi = tuple(int(i) for i in self.grid_inputs)
        if self.centers == 'grid':
            if not gi or any(i < 0 or i >= N_INPUTS for i in gi) or len(set(gi)) != len(gi):
                raise ParameterError(f'nn.grid_inputs must be distinct indices in 0..11, '
                                     f'got {list(gi)}')
            per = round(self.nodes ** (1.0 / len(gi)))
            if per ** len(gi) != self.nodes:
                raise ParameterError(f'nn.nodes must be a perfect power of len(grid_inputs)='
                                     f'{len(gi)} for a grid, got {self.nodes}')
        object.__setattr__(self, 'grid_inputs', gi)

    def _check_structured(self) -> None:
        if self.basis not in BASES:
            raise ParameterError(f'nn.basis must be one of {BASES}, got {self.basis!r}')
        lat = tuple(self.lattice)
        if len(lat) != 3 or any(isinstance(c, bool) or not isinstance(c, (int, np.integer))
                                or c < 1 for c in lat):
            raise ParameterError(f'nn.lattice must be 3 integers >= 1 (nodes per position '
                                 f'axis), got {list(lat)}')
        object.__setattr__(self, 'lattice', tuple(int(c) for c in lat))
        low = axis_vector('nn.lattice_low', self.lattice_low, 3)
        high = axis_vector('nn.lattice_high', self.lattice_high, 3)
        if np.any(high <= low):
            raise ParameterError(f'nn.lattice_high must be > nn.lattice_low on every axis, got '
                                 f'low={low.tolist()} high={high.tolist()}')
        object.__setattr__(self, 'lattice_low', low)
        object.__setattr__(self, 'lattice_high', high)
        for name in ('lattice_width', 'velocity_scale', 'acceleration_scale',
                     'friction_width'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0.0):
                raise ParameterError(f'nn.{name} must be finite and > 0, got {v!r}')
        v = self.factor_limit
        if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0.0):
            raise ParameterError(f'nn.factor_limit must be finite and >= 0, got {v!r}')

    def feature_count(self, n_joints: int = 3) -> int:
        """l, the length of S: ``nodes`` (rbf), or lattice nodes x (16 + n_joints)."""
        if self.basis == 'rbf':
            return self.nodes
        if self.basis == 'regressor':
            from .regressor import REGRESSOR_FACTORS
            return len(REGRESSOR_FACTORS)
        if self.basis == 'regressor_axes':
            from .regressor import AXIS_FACTORS
            return len(AXIS_FACTORS)
        if self.basis == 'regressor_shared':
            from .regressor import SHARED_FACTORS
            return len(SHARED_FACTORS)
        from .structured import FACTORS
        return int(np.prod(self.lattice)) * (len(FACTORS) + int(n_joints))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RBFParams):
            return NotImplemented
        return all(np.array_equal(getattr(self, f), getattr(other, f))
                   for f in ('nodes', 'centers', 'width', 'input_scale', 'range_low',
                             'range_high', 'grid_inputs', 'seed', 'basis', 'lattice',
                             'lattice_low', 'lattice_high', 'lattice_width', 'velocity_scale',
                             'acceleration_scale', 'friction_width', 'factor_limit'))

    __hash__ = None

    def make_centers(self) -> np.ndarray:
        """Return the (nodes, 12) centre matrix of this layout."""
        n, low, high = self.nodes, self.range_low, self.range_high
        if self.centers == 'literal':
            return np.zeros((n, N_INPUTS))
        if self.centers == 'random':
            rng = np.random.default_rng(self.seed)
            return low + (high - low) * rng.random((n, N_INPUTS))
        if self.centers == 'halton':
            u = np.stack([_van_der_corput(n, p, skip=self.seed + 1) for p in _PRIMES], axis=1)
            return low + (high - low) * u
        gi = self.grid_inputs
        per = round(n ** (1.0 / len(gi)))
        axes = [np.linspace(low[i], high[i], per) if per > 1 else
                np.array([0.5 * (low[i] + high[i])]) for i in gi]
        mesh = np.meshgrid(*axes, indexing='ij')
        c = np.zeros((n, N_INPUTS))
        for k, i in enumerate(gi):
            c[:, i] = mesh[k].ravel()
        return c


def _van_der_corput(n: int, base: int, skip: int) -> np.ndarray:
    out = np.empty(n)
    for k in range(n):
        i, q, denom = k + skip, 0.0, 1.0
        while i > 0:
            denom *= base
            i, r = divmod(i, base)
            q += r / denom
        out[k] = q
    return out


class RBFLayout(NamedTuple):
    """The network in the form it is evaluated in: s_j(Z) = exp(-|k o Z - c_j|^2), with
    k = input_scale / eta (``scale``, (12,)), c_j = k o mu_j (``centres``, (l, 12)) and
    |c_j|^2 (``centres_sq``, (l,)). What a compiled engine reads."""
    scale: np.ndarray
    centres: np.ndarray
    centres_sq: np.ndarray


class RBFNetwork:
    """Vectorised evaluation of S(Z) for Z of shape (..., 12)."""

    needs_dq = False

    def __init__(self, params: RBFParams) -> None:
        if params.basis != 'rbf':
            raise ParameterError(f'RBFNetwork evaluates nn.basis rbf, got {params.basis!r} '
                                 '(make_basis builds either)')
        self.params = params
        self.centers = params.make_centers()
        # fold scale and eta^2 into one weight per input: ||(Z - mu) * k||^2
        self._k = params.input_scale / np.sqrt(params.width)
        self._ck = self.centers * self._k            # (l, 12)
        self._ck2 = np.sum(self._ck ** 2, axis=1)    # (l,)

    @property
    def nodes(self) -> int:
        return self.params.nodes

    def layout(self) -> RBFLayout:
        """The scaled centres the evaluation uses (C-contiguous copies: a reader may keep
        them)."""
        return RBFLayout(np.ascontiguousarray(self._k, dtype=float).copy(),
                         np.ascontiguousarray(self._ck, dtype=float).copy(),
                         np.ascontiguousarray(self._ck2, dtype=float).copy())

    @property
    def size(self) -> int:
        return self.params.nodes

    def __call__(self, Z: np.ndarray, dq: np.ndarray | None = None) -> np.ndarray:
        """S(Z): shape (..., l); dq is not used. One matmul: |a - b|^2 = |a|^2 - 2 a.b + |b|^2."""
        zk = Z * self._k
        d2 = np.sum(zk * zk, axis=-1)[..., None] - 2.0 * (zk @ self._ck.T) + self._ck2
        return np.exp(-np.maximum(d2, 0.0))


def make_basis(params: RBFParams, n_joints: int = 3, kinematics=None):
    """The basis ``params.basis`` names: ``RBFNetwork`` or ``StructuredBasis``. Either is
    called as S(Z, dq) -> (..., l), l = ``size`` = ``params.feature_count(n_joints)``."""
    if params.basis == 'rbf':
        return RBFNetwork(params)
    if params.basis == 'regressor':
        from .regressor import RegressorBasis
        return RegressorBasis(params, n_joints, kinematics)
    if params.basis == 'regressor_axes':
        from .regressor import RegressorBasis
        return RegressorBasis(params, n_joints, kinematics, per_axis=True)
    if params.basis == 'regressor_shared':
        from .regressor import RegressorBasis
        return RegressorBasis(params, n_joints, kinematics, shared=True)
    from .structured import StructuredBasis
    return StructuredBasis(params, n_joints)
