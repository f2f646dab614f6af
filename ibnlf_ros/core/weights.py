"""Learned weights on disk: the adaptive state (W_hat per axis, p_hat) and what it belongs to.

W_hat (3, l) and p_hat (3,) of (22)-(23) are a model of one arm seen through one basis
(docs/derivations.md): the same numbers mean nothing to another basis, another centre layout,
another law or another arm. So a file records, beside the arrays, an *identity*: the law, the
joint names, the kinematic model, the box centre the basis sees positions from, and the
basis layout (every parameter that defines S(Z), the length l of S, a digest of the RBF
centres or the names of the structured factors). ``read_weights(path, expected)`` refuses a
file whose identity differs from the controller's, naming every difference with the value
in the file and the value expected; such a file is never loaded.

File format (version 1): a numpy ``.npz`` (a zip of ``.npy`` arrays), read with
``allow_pickle=False``, so a file cannot run code:

- ``meta``: a 0-d unicode array holding JSON: ``format`` ('ibnlf_ros.weights'),
  ``version`` (1), ``identity`` (compared), ``info`` (where and when the weights were
  learned: never compared) and ``sha256`` (of the bytes of W and p_hat, float64, C order);
- ``W``: float64 (3, l); ``p_hat``: float64 (3,), finite, p_hat >= 0.

A truncated, corrupt or foreign file (not a zip, a zip without these arrays, another format
name, a newer version, a digest that does not match) is refused with ``WeightsFileError``
naming what was wrong. ``write_weights`` writes to a temporary file beside the target and
renames it, so a reader never sees half a file.

A loaded state starts with no pending adaptation step (``load_into``): the first sample
computes the derivative of (22)-(23) afresh, as after a reset.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ParameterError

__all__ = ['FORMAT', 'VERSION', 'SavedWeights', 'WeightsFileError', 'WeightsMismatchError',
           'identity_of', 'kinematics_identity', 'basis_identity', 'differences',
           'write_weights', 'read_weights', 'snapshot', 'load_into']

FORMAT = 'ibnlf_ros.weights'
VERSION = 1
_ARRAYS = ('meta', 'W', 'p_hat')


class WeightsFileError(ParameterError):
    """A weights file cannot be read: missing, truncated, corrupt, or not a weights file."""


class WeightsMismatchError(WeightsFileError):
    """A weights file belongs to another controller. ``differences``: [(key, file, expected)]."""

    def __init__(self, message: str, differences: list) -> None:
        super().__init__(message)
        self.differences = differences


@dataclass(frozen=True)
class SavedWeights:
    """W (3, l) and p_hat (3,), read-only, with the identity they belong to and the info."""
    W: np.ndarray
    p_hat: np.ndarray
    identity: dict
    info: dict = field(default_factory=dict)


def kinematics_identity(kin) -> dict:
    """What identifies a kinematic model: the RRP arm by its l1, a URDF model by the SHA-256
    of its URDF text, its frames and which joints are revolute."""
    if getattr(kin, 'guards', None) == 'rrp':
        return {'model': 'rrp', 'l1': float(kin.l1)}
    sha = getattr(kin, 'urdf_sha256', None)
    if sha is not None:
        return {'model': 'urdf', 'urdf_sha256': str(sha), 'base_frame': kin.base_frame,
                'tip_frame': kin.tip_frame,
                'revolute': [bool(r) for r in np.asarray(kin.revolute)]}
    return {'model': type(kin).__name__, 'joints': int(kin.n)}


def basis_identity(nn, n_joints: int) -> dict:
    """Every parameter that defines S(Z) for ``nn`` (``RBFParams``), and l = len(S)."""
    out = {'basis': nn.basis, 'features': int(nn.feature_count(n_joints))}
    if nn.basis == 'rbf':
        centres = np.ascontiguousarray(nn.make_centers(), dtype='<f8')
        out.update(nodes=int(nn.nodes), centers=nn.centers, width=float(nn.width),
                   input_scale=_floats(nn.input_scale), range_low=_floats(nn.range_low),
                   range_high=_floats(nn.range_high), grid_inputs=list(nn.grid_inputs),
                   seed=int(nn.seed), centres_sha256=hashlib.sha256(centres.tobytes())
                   .hexdigest())
    elif nn.basis in ('regressor', 'regressor_axes', 'regressor_shared'):
        from .regressor import AXIS_FACTORS, REGRESSOR_FACTORS, SHARED_FACTORS
        out.update(velocity_scale=float(nn.velocity_scale),
                   acceleration_scale=float(nn.acceleration_scale),
                   friction_width=float(nn.friction_width),
                   factor_limit=float(nn.factor_limit),
                   factors=list({'regressor': REGRESSOR_FACTORS, 'regressor_axes':
                                 AXIS_FACTORS, 'regressor_shared': SHARED_FACTORS}[nn.basis]))
    else:
        from .structured import FACTORS
        out.update(lattice=list(nn.lattice), lattice_low=_floats(nn.lattice_low),
                   lattice_high=_floats(nn.lattice_high),
                   lattice_width=float(nn.lattice_width),
                   velocity_scale=float(nn.velocity_scale),
                   acceleration_scale=float(nn.acceleration_scale),
                   friction_width=float(nn.friction_width),
                   factor_limit=float(nn.factor_limit),
                   factors=[*FACTORS, *(f'tanh(dq{j + 1})' for j in range(n_joints))])
    return out


def identity_of(params, kinematics, law: str, joints) -> dict:
    """The identity a controller's weights carry: ``params`` (``ControllerParams``),
    ``kinematics`` (the model), ``law`` (iblf, blf, nn) and ``joints`` (the joint names, in
    the order of q)."""
    n = int(kinematics.n)
    return {'law': str(law), 'joints': [str(j) for j in joints],
            'kinematics': kinematics_identity(kinematics),
            'box_center': _floats(params.box_center),
            'basis': basis_identity(params.nn, n)}


def differences(seen: dict, expected: dict) -> list:
    """[(key, value in the file, value expected)] for every leaf that differs; dotted keys
    (``basis.lattice``); a key missing on one side has None there."""
    out = []
    _diff(seen, expected, '', out)
    return out


def _diff(a, b, prefix: str, out: list) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        keys = list(b) + [k for k in a if k not in b]
        for k in keys:
            _diff(a.get(k), b.get(k), f'{prefix}{k}.', out)
        return
    if a != b or type(a) is not type(b) and not (_number(a) and _number(b)):
        out.append((prefix[:-1], a, b))


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _floats(a) -> list:
    return [float(v) for v in np.asarray(a, dtype=float).ravel()]


def _digest(W: np.ndarray, p_hat: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(W, dtype='<f8').tobytes())
    h.update(np.ascontiguousarray(p_hat, dtype='<f8').tobytes())
    return h.hexdigest()


def _checked(W, p_hat, identity: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    W = np.asarray(W)
    p_hat = np.asarray(p_hat)
    l_ = identity.get('basis', {}).get('features') if isinstance(identity, dict) else None
    if W.dtype != np.float64 or W.ndim != 2 or W.shape[0] != 3 or \
            (l_ is not None and W.shape[1] != l_):
        raise WeightsFileError(f'{where}: W must be float64 of shape (3, {l_}), got '
                               f'{W.dtype} {W.shape}')
    if p_hat.dtype != np.float64 or p_hat.shape != (3,):
        raise WeightsFileError(f'{where}: p_hat must be float64 of shape (3,), got '
                               f'{p_hat.dtype} {p_hat.shape}')
    if not (np.isfinite(W).all() and np.isfinite(p_hat).all()):
        bad = 'W' if not np.isfinite(W).all() else 'p_hat'
        raise WeightsFileError(f'{where}: {bad} must be finite, it holds '
                               f'{int(np.count_nonzero(~np.isfinite(W if bad == "W" else p_hat)))}'
                               ' NaN or inf')
    if np.any(p_hat < 0.0):
        raise WeightsFileError(f'{where}: p_hat must be >= 0 (it estimates a bound), got '
                               f'{p_hat.tolist()}')
    return W, p_hat


def write_weights(path, W, p_hat, identity: dict, info: dict | None = None) -> Path:
    """Write W (3, l) and p_hat (3,) with their identity to ``path`` (atomically: a
    temporary file beside it, then a rename). Returns the path written."""
    path = Path(path)
    W = np.array(W, dtype=np.float64, order='C')
    p_hat = np.array(p_hat, dtype=np.float64, order='C')
    _checked(W, p_hat, identity, str(path))
    meta = {'format': FORMAT, 'version': VERSION, 'identity': identity, 'info': info or {},
            'sha256': _digest(W, p_hat)}
    text = json.dumps(meta, sort_keys=True, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            np.savez(f, meta=np.array(text), W=W, p_hat=p_hat)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def read_weights(path, expected: dict | None = None) -> SavedWeights:
    """Read a weights file; with ``expected`` (an identity, ``identity_of``) refuse it unless
    it matches, with ``WeightsMismatchError`` naming every difference. Unreadable or foreign
    files raise ``WeightsFileError``."""
    where = f'weights file {str(path)!r}'
    p = Path(path)
    if not p.is_file():
        raise WeightsFileError(f'{where}: no such file')
    try:
        with np.load(p, allow_pickle=False) as z:
            names = sorted(z.files)
            missing = [n for n in _ARRAYS if n not in names]
            if missing:
                raise WeightsFileError(f'{where}: not an ibnlf_ros weights file: it holds the '
                                       f'arrays {names}, expected {list(_ARRAYS)}')
            meta_arr, W, p_hat = z['meta'], z['W'], z['p_hat']
    except WeightsFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise WeightsFileError(f'{where}: not a readable weights file (expected a numpy .npz '
                               f'written by save_weights or simulate --weights-out): '
                               f'{type(exc).__name__}: {exc}') from None
    if meta_arr.dtype.kind != 'U' or meta_arr.shape != ():
        raise WeightsFileError(f'{where}: meta must be a JSON string, got {meta_arr.dtype} '
                               f'{meta_arr.shape}')
    try:
        meta = json.loads(str(meta_arr))
    except json.JSONDecodeError as exc:
        raise WeightsFileError(f'{where}: meta is not valid JSON: {exc}') from None
    if not isinstance(meta, dict) or meta.get('format') != FORMAT:
        seen = meta.get('format') if isinstance(meta, dict) else type(meta).__name__
        raise WeightsFileError(f'{where}: format {seen!r}, expected {FORMAT!r}')
    version = meta.get('version')
    if not isinstance(version, int) or isinstance(version, bool) or version > VERSION \
            or version < 1:
        raise WeightsFileError(f'{where}: format version {version!r}; this reads version '
                               f'{VERSION}')
    identity = meta.get('identity')
    if not isinstance(identity, dict):
        raise WeightsFileError(f'{where}: meta has no identity (what the weights belong to)')
    W, p_hat = _checked(W, p_hat, identity, where)
    if meta.get('sha256') != _digest(W, p_hat):
        raise WeightsFileError(f'{where}: the arrays do not match their recorded SHA-256 '
                               f'(the file is corrupt)')
    if expected is not None:
        diffs = differences(identity, expected)
        if diffs:
            lines = '; '.join(f'{k}: file {_show(a)}, expected {_show(b)}'
                              for k, a, b in diffs)
            raise WeightsMismatchError(f'{where} belongs to another controller, not loaded '
                                       f'({len(diffs)} difference'
                                       f'{"s" if len(diffs) > 1 else ""}): {lines}', diffs)
    W.setflags(write=False)
    p_hat.setflags(write=False)
    info = meta.get('info') if isinstance(meta.get('info'), dict) else {}
    return SavedWeights(W, p_hat, identity, info)


def _show(v) -> str:
    if v is None:
        return '(none)'
    text = json.dumps(v)
    return text if len(text) <= 120 else text[:117] + '...'


def snapshot(law, robot: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Copies of W (3, l) and p_hat (3,) of robot ``robot`` of an adaptive law (``state``)."""
    st = law.state
    return np.array(st.W[robot], dtype=np.float64), np.array(st.p_hat[robot], dtype=np.float64)


def load_into(law, W, p_hat) -> None:
    """Set an adaptive law's W and p_hat, for every robot of its batch (W (3, l) or (N, 3, l),
    p_hat (3,) or (N, 3)); no adaptation step is pending afterwards."""
    st = law.state
    W = np.asarray(W, dtype=float)
    p_hat = np.asarray(p_hat, dtype=float)
    if W.shape[-2:] != st.W.shape[-2:] or W.ndim not in (2, 3) or \
            (W.ndim == 3 and W.shape[0] not in (1, st.W.shape[0])):
        raise ParameterError(f'W must have shape {st.W.shape[1:]} or {st.W.shape}, got '
                             f'{W.shape}')
    if p_hat.shape not in ((3,), (1, 3), st.p_hat.shape):
        raise ParameterError(f'p_hat must have shape (3,) or {st.p_hat.shape}, got '
                             f'{p_hat.shape}')
    st.W[...] = W
    st.p_hat[...] = p_hat
    st.S[...] = 0.0
    st.omega[...] = 0.0
    st.dp[...] = 0.0
    st.active[...] = False
