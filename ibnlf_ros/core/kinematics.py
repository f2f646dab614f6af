"""Kinematic models the controller knows: FK x(q) and Jacobian J(q) = dx/dq, for n joints.

The protocol (what the controller, the plant and the tools use):

- ``n``: the joint count; ``joint_names``: their names in the order of q;
- ``revolute``: (n,) bool, True for a revolute joint, False for a prismatic one;
- ``effort_limit``: (n,) limits the model declares (URDF ``<limit effort>``), or None;
- ``position_limits``: ((n,), (n,)) lower and upper joint limits, or None;
- ``fk(q)`` (..., 3), ``jacobian(q)`` (..., 3, n), ``fk_jacobian(q)`` both at once, with
  optional leading batch dimensions on q (..., n);
- ``guards``: 'rrp' for the paper's arm, whose singular cylinder and light spin the
  saturation module guards against (``core.saturation``); None for any other model.

Two models: ``RRPKinematics``, the paper's RRP arm (docs/derivations.md), hand-written, with IK;
joint order q = (q1, q2, q3) [rad, rad, m], task axis x1 vertical. ``UrdfKinematics``, any
serial chain of revolute and prismatic joints from a URDF, through Pinocchio: x is the
position of ``tip_frame`` in ``base_frame``.

These are known to the controller. The dynamics are not, and live in ``sim_plant``.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ParameterError, UnreachableError

__all__ = ['RRPKinematics', 'UrdfKinematics', 'make_kinematics', 'ROBOTS', 'read_urdf',
           'resolve_urdf_path', 'load_pinocchio_model']


@dataclass(frozen=True)
class RRPKinematics:
    l1: float = 0.3
    n = 3                         # joints: what a law sizes q, dq and tau by
    joint_names = ('joint1', 'joint2', 'joint3')
    revolute = np.array([True, True, False])
    effort_limit = None
    position_limits = None
    guards = 'rrp'

    def __post_init__(self) -> None:
        if not (np.isfinite(self.l1) and self.l1 > 0.0):
            raise ParameterError(f'l1 must be finite and > 0, got {self.l1!r}')

    def fk(self, q: np.ndarray) -> np.ndarray:
        """p(q) = [q3 c, l1 cos q1 - q3 s sin q1, l1 sin q1 + q3 s cos q1]."""
        q = np.asarray(q, dtype=float)
        q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
        s, c = np.sin(q2), np.cos(q2)
        s1, c1 = np.sin(q1), np.cos(q1)
        return np.stack([q3 * c, self.l1 * c1 - q3 * s * s1, self.l1 * s1 + q3 * s * c1], -1)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """J = dp/dq, shape (..., 3, 3); det J = -q3^2 s."""
        q = np.asarray(q, dtype=float)
        q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
        s, c = np.sin(q2), np.cos(q2)
        s1, c1 = np.sin(q1), np.cos(q1)
        zero = np.zeros_like(q1)
        rows = [
            [zero, -q3 * s, c],
            [-self.l1 * s1 - q3 * s * c1, -q3 * c * s1, -s * s1],
            [self.l1 * c1 - q3 * s * s1, q3 * c * c1, s * c1],
        ]
        return np.stack([np.stack(r, -1) for r in rows], -2)

    def fk_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p(q), J(q)) sharing the trigonometry; shapes (..., 3) and (..., 3, 3)."""
        q = np.asarray(q, dtype=float)
        if q.size == 3:                        # one arm: floats are ~5x faster than arrays
            q1, q2, q3 = q.ravel().tolist()
            s, c, s1, c1 = math.sin(q2), math.cos(q2), math.sin(q1), math.cos(q1)
            qs, l1 = q3 * s, self.l1
            x = np.array([q3 * c, l1 * c1 - qs * s1, l1 * s1 + qs * c1])
            J = np.array([[0.0, -qs, c],
                          [-l1 * s1 - qs * c1, -q3 * c * s1, -s * s1],
                          [l1 * c1 - qs * s1, q3 * c * c1, s * c1]])
            return x.reshape(q.shape), J.reshape(q.shape + (3,))
        q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
        s, c = np.sin(q2), np.cos(q2)
        s1, c1 = np.sin(q1), np.cos(q1)
        qs, l1 = q3 * s, self.l1
        J = np.empty(q.shape + (3,))
        J[..., 0, 0] = 0.0
        J[..., 0, 1] = -qs
        J[..., 0, 2] = c
        J[..., 1, 0] = -l1 * s1 - qs * c1
        J[..., 1, 1] = -q3 * c * s1
        J[..., 1, 2] = -s * s1
        J[..., 2, 0] = l1 * c1 - qs * s1
        J[..., 2, 1] = q3 * c * c1
        J[..., 2, 2] = s * c1
        x = np.empty(q.shape)
        x[..., 0] = q3 * c
        x[..., 1] = l1 * c1 - qs * s1
        x[..., 2] = l1 * s1 + qs * c1
        return x, J

    def ik(self, x: np.ndarray) -> np.ndarray:
        """Inverse kinematics on the branch q3 > 0, sin q2 > 0.

        Raises UnreachableError for x2^2 + x3^2 <= l1^2 (the arm cannot reach inside the
        cylinder of radius l1 about the vertical axis).
        """
        x = np.asarray(x, dtype=float)
        r2 = x[..., 1] ** 2 + x[..., 2] ** 2
        bad = r2 <= self.l1 ** 2
        if np.any(bad):
            pts = np.atleast_2d(x)[np.atleast_1d(bad)]
            raise UnreachableError(
                f'point {pts[0].tolist()} is unreachable: x2^2 + x3^2 = '
                f'{float(np.atleast_1d(r2)[np.atleast_1d(bad)][0]):.6g} must be > l1^2 = '
                f'{self.l1 ** 2:.6g}')
        b = np.sqrt(r2 - self.l1 ** 2)
        q3 = np.sqrt(x[..., 0] ** 2 + b ** 2)
        q2 = np.arctan2(b, x[..., 0])
        q1 = np.arctan2(x[..., 2], x[..., 1]) - np.arctan2(b, self.l1)
        return np.stack([q1, q2, q3], -1)


def resolve_urdf_path(path: str) -> Path:
    """A URDF file name: a path, or ``package://NAME/REL`` as ROS writes it.

    ``package://ibnlf_ros/...`` is this package's share directory (its ``config/`` in a
    source checkout), ``package://example-robot-data/...`` the robots that ship in the PyPI
    package ``example-robot-data`` (share/example-robot-data of its cmeel prefix), and any
    other NAME is looked up under ``share/NAME`` of AMENT_PREFIX_PATH.
    """
    if not path.startswith('package://'):
        p = Path(path).expanduser()
        if not p.is_file():
            raise ParameterError(f'robot_description_file: no such file {path!r}')
        return p
    name, _, rel = path[len('package://'):].partition('/')
    cands = []
    if name == 'ibnlf_ros':
        here = Path(__file__).resolve().parent
        cands.append(here.parents[1] / rel)                       # source checkout
        cands += [parent / 'share' / 'ibnlf_ros' / rel for parent in here.parents]
    cands += [Path(p) / 'cmeel.prefix' / 'share' / name / rel for p in sys.path if p]
    cands += [Path(p) / 'share' / name / rel
              for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for c in cands:
        if c.is_file():
            return c
    hint = ('; it is not a ROS Jazzy package: pip install example-robot-data==6.0.0'
            if name == 'example-robot-data' else '')
    raise ParameterError(f'robot_description_file: cannot find {path!r} (looked in the share '
                         f'directories of {name!r}: this package, the cmeel prefix of the '
                         f'Python path, AMENT_PREFIX_PATH){hint}')


def read_urdf(robot_description: str = '', robot_description_file: str = '') -> str:
    """The URDF XML: ``robot_description`` itself when given, else the file's text."""
    if robot_description.strip():
        return robot_description
    if not robot_description_file:
        raise ParameterError('robot: urdf needs robot_description (the URDF XML) or '
                             'robot_description_file (a path or package:// URI); both are '
                             'empty')
    return resolve_urdf_path(robot_description_file).read_text()


def _pinocchio():
    try:
        import pinocchio
    except ImportError as exc:            # pragma: no cover - pin is a dependency
        raise ParameterError(f'robot: urdf needs Pinocchio (PyPI pin): {exc}') from exc
    return pinocchio


def load_pinocchio_model(urdf_xml: str, base_frame: str, tip_frame: str, joints=None,
                         reference=None):
    """(model, joint_names) of the chain base_frame -> tip_frame, other joints locked.

    ``joints`` None: every joint on the path from base_frame to tip_frame, root first.
    Otherwise the named joints (any order: q follows ``joints``), each revolute or
    prismatic (one degree of freedom), and every other joint of the URDF is locked at
    ``reference`` (a dict name -> position; default the neutral position, 0, clipped into
    the joint's limits), e.g. the fingers of a gripper.
    """
    pin = _pinocchio()
    try:
        full = pin.buildModelFromXML(urdf_xml)
    except (RuntimeError, ValueError) as exc:
        raise ParameterError(f'robot_description: not a URDF Pinocchio can read: {exc}') \
            from None
    for f in (base_frame, tip_frame):
        if not full.existFrame(f):
            names = sorted({fr.name for fr in full.frames} - {'universe'})
            raise ParameterError(f'frame {f!r} is not in the URDF; its frames are {names}')
    movable = [full.names[i] for i in range(1, full.njoints)]
    if joints is None or len(joints) == 0:
        def chain(frame):
            j = full.frames[full.getFrameId(frame)].parentJoint
            out = []
            while j > 0:
                out.append(j)
                j = full.parents[j]
            return out
        below_base = set(chain(base_frame))
        joints = [full.names[j] for j in reversed(chain(tip_frame)) if j not in below_base]
        if not joints:
            raise ParameterError(f'no joint moves {tip_frame!r} relative to {base_frame!r}')
    joints = [str(j) for j in joints]
    unknown = [j for j in joints if j not in movable]
    if unknown:
        raise ParameterError(f'joints {unknown} are not movable joints of the URDF; it has '
                             f'{movable}')
    if len(set(joints)) != len(joints):
        raise ParameterError(f'joints must be distinct, got {joints}')
    for j in joints:
        jm = full.joints[full.getJointId(j)]
        if jm.nq != 1 or jm.nv != 1:
            raise ParameterError(f'joint {j!r} ({jm.shortname()}) has {jm.nq} position '
                                 'coordinates; only revolute and prismatic joints are '
                                 'supported (a continuous joint: give it limits)')
    q_ref = pin.neutral(full)
    reference = dict(reference or {})
    for name in movable:
        jm = full.joints[full.getJointId(name)]
        if name in reference:
            q_ref[jm.idx_q] = float(reference[name])
        elif jm.nq == 1:
            lo, hi = full.lowerPositionLimit[jm.idx_q], full.upperPositionLimit[jm.idx_q]
            q_ref[jm.idx_q] = min(max(q_ref[jm.idx_q], lo), hi) if lo <= hi else q_ref[jm.idx_q]
    lock = [full.getJointId(j) for j in movable if j not in joints]
    model = pin.buildReducedModel(full, lock, q_ref) if lock else full
    return model, joints


class UrdfKinematics:
    """FK and J of a serial chain from a URDF, by Pinocchio. See the module docstring.

    x = position of ``tip_frame`` in ``base_frame`` [m]; J (3, n) its derivative with respect
    to q in the order of ``joint_names``. The base frame may move with the joints: then J is
    R_b^T (J_t - J_b + [p_t - p_b]x w_b), from the world-aligned Jacobians of both frames.
    """

    guards = None

    def __init__(self, urdf_xml: str, base_frame: str, tip_frame: str, joints=None,
                 reference=None) -> None:
        pin = _pinocchio()
        self._pin = pin
        self.base_frame, self.tip_frame = str(base_frame), str(tip_frame)
        # what a saved weights file records of this model (ibnlf_ros.core.weights)
        self.urdf_sha256 = hashlib.sha256(urdf_xml.encode('utf-8')).hexdigest()
        self.model, names = load_pinocchio_model(urdf_xml, base_frame, tip_frame, joints,
                                                 reference)
        m = self.model
        self.data = m.createData()
        self.joint_names = tuple(names)
        self.n = len(names)
        jids = [m.getJointId(j) for j in names]
        self._iq = np.array([m.joints[j].idx_q for j in jids])
        self._iv = np.array([m.joints[j].idx_v for j in jids])
        # JointModelRX/RY/RZ/RevoluteUnaligned; prismatic ones are JointModelP...
        self.revolute = np.array([m.joints[j].shortname().startswith('JointModelR')
                                  for j in jids])
        eff = np.asarray(m.effortLimit, dtype=float)[self._iv]
        self.effort_limit = eff if np.all(np.isfinite(eff) & (eff > 0.0)) else None
        lo = np.asarray(m.lowerPositionLimit, dtype=float)[self._iq]
        hi = np.asarray(m.upperPositionLimit, dtype=float)[self._iq]
        self.position_limits = (lo, hi) if np.all(np.isfinite(lo) & np.isfinite(hi)
                                                 & (hi > lo)) else None
        self._fb = m.getFrameId(self.base_frame)
        self._ft = m.getFrameId(self.tip_frame)
        self._q = pin.neutral(m)
        # the base is fixed when no joint of the model supports it
        self._base_fixed = m.frames[self._fb].parentJoint == 0
        self._world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        if self._base_fixed:
            pin.framesForwardKinematics(m, self.data, self._q)
            Mb = self.data.oMf[self._fb]
            self._Rb_T = np.array(Mb.rotation).T.copy()
            self._pb = np.array(Mb.translation).copy()

    def full_q(self, q) -> np.ndarray:
        """The model's configuration vector for one q (n,) in the order of joint_names."""
        self._q[self._iq] = q
        return self._q

    def _one(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pin, m, d = self._pin, self.model, self.data
        qm = self.full_q(q)
        pin.computeJointJacobians(m, d, qm)
        pin.updateFramePlacements(m, d)
        Jt = pin.getFrameJacobian(m, d, self._ft, self._world)
        pt = d.oMf[self._ft].translation
        if self._base_fixed:
            Rt = self._Rb_T
            x = Rt @ (pt - self._pb)
            J = Rt @ Jt[:3, self._iv]
            return x, J
        Jb = pin.getFrameJacobian(m, d, self._fb, self._world)
        Mb = d.oMf[self._fb]
        Rt = Mb.rotation.T
        r = pt - Mb.translation
        cross = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        J = Rt @ (Jt[:3] - Jb[:3] + cross @ Jb[3:])[:, self._iv]
        return Rt @ r, J

    def fk_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (self.n,):
            raise ParameterError(f'q must have {self.n} joints ({list(self.joint_names)}) on '
                                 f'its last axis, got shape {q.shape}')
        flat = q.reshape(-1, self.n)
        x = np.empty((flat.shape[0], 3))
        J = np.empty((flat.shape[0], 3, self.n))
        for i, qi in enumerate(flat):
            x[i], J[i] = self._one(qi)
        return x.reshape(q.shape[:-1] + (3,)), J.reshape(q.shape[:-1] + (3, self.n))

    def fk(self, q) -> np.ndarray:
        return self.fk_jacobian(q)[0]

    def jacobian(self, q) -> np.ndarray:
        return self.fk_jacobian(q)[1]


ROBOTS = ('rrp', 'urdf')


def make_kinematics(name: str, robot_description: str = '', robot_description_file: str = '',
                    base_frame: str = '', tip_frame: str = '', joints=None):
    """The model ``robot`` names: 'rrp', or 'urdf' from a URDF string or file."""
    if name == 'rrp':
        return RRPKinematics()
    if name == 'urdf':
        if not base_frame or not tip_frame:
            raise ParameterError('robot: urdf needs base_frame and tip_frame (frame names of '
                                 f'the URDF), got base_frame={base_frame!r}, '
                                 f'tip_frame={tip_frame!r}')
        return UrdfKinematics(read_urdf(robot_description, robot_description_file),
                              base_frame, tip_frame, joints)
    raise ParameterError(f'robot must be one of {list(ROBOTS)}, got {name!r}')
