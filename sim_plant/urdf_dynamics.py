"""Dynamics of any serial arm from its URDF, by Pinocchio (the plant side of issue 13,
docs/history.md).

M(q) qdd + C(q, qd) qd + G(q) + F(qd) = tau, with the forward dynamics by the articulated-body
algorithm (``pinocchio.aba``), friction per joint F = f_v qd + f_c tanh(qd / eps_c) (f_v, f_c
the URDF's ``<dynamics damping friction>``, times ``friction_scale``), gravity ``gravity``
[m/s^2] along -z of the URDF's root frame, and a payload as a point mass at the origin of
``tip_frame``. Joints outside ``joints`` are locked at their neutral position (a gripper's
fingers), joints follow the order of ``joints``. Same interface as ``RRPDynamics``:
arrays with optional leading batch dimensions, q of shape (..., n).

A batch of N robots with a payload each (Monte Carlo): ``payload`` of shape (N,) gives every
run its own Pinocchio model (one per distinct payload, shared by equal ones), and the batched
methods take q of shape (N, n), row i on run i's model: a Python loop over Pinocchio per
robot (``acceleration``: one ``aba`` per robot and call).
"""

from __future__ import annotations

import numpy as np

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import load_pinocchio_model

__all__ = ['UrdfDynamics']


class UrdfDynamics:
    def __init__(self, urdf_xml: str, joints, tip_frame: str = '', gravity: float = 9.81,
                 payload: float = 0.0, mass_scale: float = 1.0, friction_scale: float = 1.0,
                 friction_epsilon: float = 0.01, base_frame: str = '') -> None:
        import pinocchio as pin
        self._pin = pin
        base = base_frame or tip_frame
        if not tip_frame:
            raise ParameterError('model urdf needs tip_frame (where a payload sits)')
        pl = np.asarray(payload, dtype=float).reshape(-1)
        if pl.size == 0 or not np.all(np.isfinite(pl) & (pl >= 0.0)):
            raise ParameterError(f'payload must be finite and >= 0 [kg], one value or one per '
                                 f'run, got {np.asarray(payload).tolist()}')
        payload = float(pl[0])
        model, names = load_pinocchio_model(urdf_xml, base, tip_frame, list(joints) or None)
        if not base_frame and not joints:
            raise ParameterError('model urdf needs joints (the driven joints) or base_frame')
        self.joint_names = tuple(names)
        self.n = len(names)
        if mass_scale != 1.0:
            for i in range(1, model.njoints):
                I = model.inertias[i]
                model.inertias[i] = pin.Inertia(I.mass * mass_scale, I.lever,
                                                I.inertia * mass_scale)
        model.gravity.linear = np.array([0.0, 0.0, -float(gravity)])
        self._tip = tip_frame
        bare = pin.Model(model)
        self.payload = payload
        self.model = self._with_payload(bare, payload)
        self.data = self.model.createData()
        # per-run payloads: one model (and data) per run, equal payloads sharing one
        self.payloads = pl if pl.size > 1 else None
        self._runs = None
        if self.payloads is not None:
            cache = {}
            for m in pl.tolist():
                if m not in cache:
                    mm = self._with_payload(bare, m)
                    cache[m] = (mm, mm.createData())
            self._runs = [cache[m] for m in pl.tolist()]
        jids = [model.getJointId(j) for j in names]
        self._iq = np.array([model.joints[j].idx_q for j in jids])
        self._iv = np.array([model.joints[j].idx_v for j in jids])
        self.fv = np.asarray(model.damping, dtype=float)[self._iv] * friction_scale
        self.fc = np.asarray(model.friction, dtype=float)[self._iv] * friction_scale
        self.eps = float(friction_epsilon)
        eff = np.asarray(model.effortLimit, dtype=float)[self._iv]
        self.effort_limit = eff if np.all(np.isfinite(eff) & (eff > 0.0)) else None
        # the driven joints are the model's whole q and v, in order: no copy in and out
        self._direct = (model.nq == model.nv == self.n
                        and np.array_equal(self._iq, np.arange(self.n))
                        and np.array_equal(self._iv, np.arange(self.n)))
        self._qm = pin.neutral(model)
        self._vm = np.zeros(model.nv)
        self._tm = np.zeros(model.nv)

    def _with_payload(self, bare, payload: float):
        """A copy of ``bare`` with a point mass ``payload`` at the origin of tip_frame."""
        pin = self._pin
        model = pin.Model(bare)
        if payload > 0.0:
            f = model.frames[model.getFrameId(self._tip)]
            model.inertias[f.parentJoint] = model.inertias[f.parentJoint] + pin.Inertia(
                payload, np.array(f.placement.translation), np.zeros((3, 3)))
        return model

    def _model_of(self, i: int):
        """(model, data) of batch row i: the run's own with per-run payloads."""
        return (self.model, self.data) if self._runs is None else self._runs[i]

    # -- one configuration in the model's order -------------------------------------------
    def _set(self, q, dq=None):
        self._qm[self._iq] = q
        if dq is not None:
            self._vm[self._iv] = dq
        return self._qm, self._vm

    def _each(self, fn, *arrays, shape_out):
        """Apply ``fn(model, data, *row)`` to every configuration of a batch; arrays (..., n).

        With per-run payloads the batch must be (N, n), one row per run (or (n,) for N = 1).
        """
        a0 = np.asarray(arrays[0], dtype=float)
        flat = [np.asarray(a, dtype=float).reshape(-1, self.n) for a in arrays]
        if self._runs is not None and (a0.ndim != 2 or a0.shape[0] != len(self._runs)):
            raise ParameterError(f'this model has {len(self._runs)} runs, one payload each: q '
                                 f'must have shape ({len(self._runs)}, {self.n}), got '
                                 f'{a0.shape}')
        out = np.empty((flat[0].shape[0],) + shape_out)
        for i, row in enumerate(zip(*flat)):
            out[i] = fn(*self._model_of(i), *row)
        return out.reshape(a0.shape[:-1] + shape_out)

    def friction(self, dq):
        dq = np.asarray(dq, dtype=float)
        return self.fv * dq + self.fc * np.tanh(dq / self.eps)

    def _acc_one(self, model, data, q, dq, tau):
        if self._direct:                # the same values into the same ABA, fewer copies
            tm = tau - (self.fv * dq + self.fc * np.tanh(dq / self.eps))
            return np.array(self._pin.aba(model, data, q, dq, tm))
        qm, vm = self._set(q, dq)
        self._tm[self._iv] = tau - (self.fv * dq + self.fc * np.tanh(dq / self.eps))
        a = self._pin.aba(model, data, qm, vm, self._tm)
        return np.array(a)[self._iv]

    def row_acceleration(self, i: int = 0):
        """qdd(q, dq, tau) of batch row i on (n,) arrays: ``acceleration`` of that row, the
        same arithmetic without the batch's per-call bookkeeping (``integrator.rk4_hold``
        steps a one-arm batch with it)."""
        model, data = self._model_of(i)
        return lambda q, dq, tau: self._acc_one(model, data, q, dq, tau)

    def acceleration(self, q, dq, tau):
        """qdd by ABA: M qdd = tau - C qd - G - F."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 1 and self._runs is None:
            return self._acc_one(self.model, self.data, q, np.asarray(dq, dtype=float),
                                 np.asarray(tau, dtype=float))
        dq = np.asarray(dq, dtype=float)
        tau = np.asarray(tau, dtype=float)
        if q.shape == dq.shape == tau.shape:          # the plant's case: no broadcast to do
            return self._each(self._acc_one, q, dq, tau, shape_out=(self.n,))
        shape = np.broadcast_shapes(q.shape, np.shape(dq), np.shape(tau))
        return self._each(self._acc_one, np.broadcast_to(q, shape), np.broadcast_to(dq, shape),
                          np.broadcast_to(tau, shape), shape_out=(self.n,))

    def _perm(self, A):
        return A[np.ix_(self._iv, self._iv)]

    def inertia(self, q):
        pin = self._pin

        def one(model, data, qi):
            M = np.array(pin.crba(model, data, self._set(qi)[0]))
            M = np.triu(M) + np.triu(M, 1).T          # crba fills the upper triangle
            return self._perm(M)
        return self._each(one, q, shape_out=(self.n, self.n))

    def coriolis(self, q, dq):
        pin = self._pin

        def one(model, data, qi, dqi):
            qm, vm = self._set(qi, dqi)
            return self._perm(np.array(pin.computeCoriolisMatrix(model, data, qm, vm)))
        return self._each(one, q, dq, shape_out=(self.n, self.n))

    def gravity(self, q):
        pin = self._pin
        return self._each(lambda m, d, qi: np.array(pin.computeGeneralizedGravity(
            m, d, self._set(qi)[0]))[self._iv], q, shape_out=(self.n,))

    def potential_energy(self, q):
        pin = self._pin
        return self._each(lambda m, d, qi: pin.computePotentialEnergy(
            m, d, self._set(qi)[0]), q, shape_out=())

    def energy(self, q, dq):
        M = self.inertia(q)
        dq = np.asarray(dq, dtype=float)
        return 0.5 * np.einsum('...i,...ij,...j->...', dq, M, dq) + self.potential_energy(q)
