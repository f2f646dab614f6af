"""One robot, one sample, compiled: ``CompiledModel`` packs a ``ControllerParams`` of the RRP
arm into the records of ``clib`` and the adaptive state into arrays, and ``step`` calls
engine.c's ``ibnlf_step_one`` (the same ``step`` as the offline engine's ``_block``).

The controller node's compiled hot path (``ibnlf_ros.nodes.rt``) hands a ``CompiledModel``
to its C thread (``model_struct``); this module also runs it from Python, which is how
``test/integration/test_step_one.py`` holds it to ``IblfController.step`` to 1e-9.
No ROS here.
"""

from __future__ import annotations

import ctypes
from types import SimpleNamespace

import numpy as np

from ...core import saturation
from ...core.errors import ReferenceError_
from ...core.rbf import RBFNetwork
from ...core.structured import StructuredBasis
from . import clib

__all__ = ['OneStep', 'CompiledModel', 'unsupported', 'declare_step_one', 'layer', 'params_record']

_D = ctypes.c_double
_I64 = ctypes.c_int64
_P = ctypes.c_void_p


class OneStep(ctypes.Structure):
    """engine.c's OneStep: what one sample computed (the diagnostics the node reads)."""

    _fields_ = [('x', _D * 3), ('z', _D * 3), ('omega', _D * 3), ('tau_x', _D * 3),
                ('tau_unsaturated', _D * 3), ('weight_norms', _D * 3), ('p_hat', _D * 3),
                ('barrier_margin', _D * 3), ('shortfall', _D * 3), ('adapted_dt', _D),
                ('saturated', _I64), ('violation', _I64), ('dt_capped', _I64)]


def declare_step_one(lib) -> None:
    f = lib.ibnlf_step_one
    f.restype = ctypes.c_int
    f.argtypes = ([_P] * 5 + [_D, _I64] + [_P] * 6 + [ctypes.POINTER(clib.IblfParams),
                                                   ctypes.POINTER(clib.RbfLayout),
                                                   ctypes.POINTER(clib.StructuredLayout),
                                                   _P, _D, _P, _P, ctypes.POINTER(OneStep)])


def unsupported(robot: str, law: str, params) -> str | None:
    """Why the compiled step cannot run this controller, or None when it can."""
    if robot != 'rrp':
        return f'the compiled hot path runs the RRP arm only (robot rrp), got robot {robot!r}'
    if law != 'iblf':
        return f'the compiled hot path runs law iblf only, got law {law!r}'
    if np.any(params.box_center != 0.0):
        return (f'the compiled hot path knows only a box centred at the origin, got '
                f'box_center {params.box_center.tolist()}')
    if params.nn.basis in ('regressor', 'regressor_axes'):
        return (f'the compiled hot path has no nn.basis {params.nn.basis} (of the regressor '
                f'bases, regressor_shared only)')
    return None


def layer(p, kin):
    """(net record or None, lattice record or None, l, S_prev length, scratch length, same,
    input_scale) of the NN of ``p`` (as batch.prepare packs them)."""
    from .batch import factor_centres
    if p.nn.basis == 'regressor_shared':          # in IblfParams (params_record): no layout
        from ...core.regressor import SHARED_FACTORS
        size = len(SHARED_FACTORS)
        return None, None, size, 3 * size, 1, np.zeros(size, np.uint8), np.zeros(12)
    if p.nn.basis == 'rbf':
        layout = RBFNetwork(p.nn).layout()
        ck, ck2 = layout.centres, layout.centres_sq
        kidx = np.flatnonzero(layout.scale != 0.0).astype(np.int64)
        factored, fidx, fval, fcount = factor_centres(ck, kidx)
        nodes = int(p.nn.nodes)
        net = clib.RbfLayout.of(nodes=nodes, centres=ck, centres_sq=ck2, kidx=kidx,
                                nk=kidx.size, factored=int(factored), fidx=fidx,
                                fcols=fidx.shape[1], fval=fval, fwidth=fval.shape[1],
                                fcount=fcount)
        same = np.zeros(max(nodes, 1), dtype=np.uint8)
        if factored and nodes > 1:
            same[1:] = np.all(fidx[1:] == fidx[:-1], axis=1)
        scratch = max(kidx.size, 1) * max(fval.shape[1], 1)
        return net, None, nodes, nodes, scratch, same, layout.scale
    lay = StructuredBasis(p.nn, kin.n).layout()
    lat = clib.StructuredLayout.of(
        lattice=lay.lattice, centres_x1=lay.centres[0], centres_x2=lay.centres[1],
        centres_x3=lay.centres[2], inv_width=lay.inv_width,
        inv_acceleration=lay.inv_acceleration, inv_velocity=lay.inv_velocity,
        inv_friction=lay.inv_friction, factor_limit=lay.factor_limit,
        n_joints=lay.n_joints, factors=lay.factors, size=lay.size)
    s_row = sum(lay.lattice) + lay.factors
    return (None, lat, int(lay.size), s_row, s_row, np.zeros(max(lay.size, 1), np.uint8),
            np.zeros(12))


def params_record(p, kin, input_scale) -> clib.IblfParams:
    reg = p.nn.basis == 'regressor_shared'
    b_decel, b_gain, b_zone, b_stiff = saturation.brake_parameters(p.effort_limit,
                                                                   p.safety_mass, p.kc)
    r_min, k_decel, k_gain, k_stiff = saturation.keep_out_parameters(p.effort_limit,
                                                                     p.safety_mass, kin.l1)
    return clib.IblfParams.of(
        kc=p.kc, kz=p.kz, kw=p.kw, gamma=p.gamma, sigma=p.sigma, sigma_p=p.sigma_p,
        delta=p.delta, effort_limit=p.effort_limit, brake_zone=b_zone,
        brake_stiffness=b_stiff, brake_decel=b_decel, brake_gain=b_gain, keep_r_min=r_min,
        keep_decel=k_decel, keep_gain=k_gain, keep_stiffness=k_stiff,
        keep_zone=saturation.KEEP_OUT_ZONE, spin_speed=saturation.spin_speed(p.effort_limit),
        spin_gain=saturation.SPIN_GAIN, max_adaptation_dt=p.max_adaptation_dt,
        input_scale=input_scale, freeze_on_brake=int(p.adaptation_freeze == 'brakes'),
        max_error=p.adaptation_max_error, regressor=int(reg), reg_inv_acceleration=(
            1.0 / p.nn.acceleration_scale if reg else 0.0),
        reg_inv_velocity=1.0 / p.nn.velocity_scale if reg else 0.0,
        reg_inv_friction=1.0 / p.nn.friction_width if reg else 0.0,
        reg_factor_limit=p.nn.factor_limit if reg else 0.0)


class CompiledModel:
    """A one-robot iBLF controller of the RRP arm in engine.c's records and arrays, with
    ``IblfController``'s interface for one robot: ``step``, ``set_params``,
    ``reset_adaptation``, ``discard_pending``, ``frozen``, ``state.W`` / ``state.p_hat``
    ((1, 3, l) and (1, 3), so ``core.weights.snapshot`` and ``load_into`` work)."""

    def __init__(self, params, kinematics, lib=None) -> None:
        why = unsupported('rrp' if getattr(kinematics, 'guards', None) == 'rrp' else 'urdf',
                          'iblf', params)
        if why is not None:
            raise ValueError(why)
        self.kinematics = kinematics
        self.lib = lib if lib is not None else clib.library()
        declare_step_one(self.lib)
        self.frozen = False
        self._layer_of(params)
        self.reset_adaptation()

    def _layer_of(self, params) -> None:
        self.params = params
        net, lat, nodes, s_row, scratch, same, scale = layer(params, self.kinematics)
        self.net, self.lat, self.nodes, self.same, self._scale = net, lat, nodes, same, scale
        self.record = params_record(params, self.kinematics, scale)
        self.E = np.zeros(max(scratch, 1))
        self.state = SimpleNamespace(W=np.zeros((1, 3, nodes)), p_hat=np.zeros((1, 3)),
                                     S=np.zeros((1, s_row)), omega=np.zeros((1, 3)),
                                     dp=np.zeros((1, 3)), active=np.zeros(1, dtype=np.uint8))

    def set_params(self, params) -> None:
        """As IblfController.set_params: the weights stay when the NN is the same."""
        if params.nn != self.params.nn:
            self._layer_of(params)
            self.reset_adaptation()
        else:                      # input_scale belongs to the NN: the same
            self.params = params
            self.record = params_record(params, self.kinematics, self._scale)

    def reset_adaptation(self) -> None:
        st, p = self.state, self.params
        st.W[...] = float(p.weight_initial)
        st.p_hat[...] = p.p_hat_initial
        st.S[...] = 0.0
        st.omega[...] = 0.0
        st.dp[...] = 0.0
        st.active[...] = 0

    def discard_pending(self) -> None:
        self.state.active[...] = 0

    def step(self, q, dq, x_ref, dx_ref, ddx_ref, dt: float):
        """(tau (3,), OneStep); ReferenceError_ or ValueError as IblfController.step."""
        v = np.ascontiguousarray(np.array([q, dq, x_ref, dx_ref, ddx_ref], dtype=float))
        if v.shape != (5, 3):
            raise ValueError(f'q, dq, x_ref, dx_ref, ddx_ref must each have shape (3,), got '
                             f'{v.shape}')
        st = self.state
        tau = np.zeros(3)
        out = OneStep()
        base = v.ctypes.data
        rc = self.lib.ibnlf_step_one(
            base, base + 24, base + 48, base + 72, base + 96, float(dt), int(self.frozen),
            st.W.ctypes.data, st.p_hat.ctypes.data, st.S.ctypes.data, st.omega.ctypes.data,
            st.dp.ctypes.data, st.active.ctypes.data, ctypes.byref(self.record),
            None if self.net is None else ctypes.byref(self.net),
            None if self.lat is None else ctypes.byref(self.lat), self.same.ctypes.data,
            float(self.kinematics.l1), self.E.ctypes.data, tau.ctypes.data, ctypes.byref(out))
        if rc == 1:
            raise ReferenceError_(f'x_ref {v[2].tolist()} leaves the constraint set |x_i| < '
                                  f'kc_i = {self.params.kc.tolist()}')
        if rc == 2:
            raise ValueError(f'inputs must be finite and within +-1e6, got q {v[0].tolist()}, '
                             f'dq {v[1].tolist()}, x_ref {v[2:].tolist()}, dt {dt!r}')
        return tau, out
