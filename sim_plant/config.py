"""The plant node's parameters (schema in ``ibnlf_ros.params.plant``) mapped to the model."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import RRPKinematics, read_urdf
from ibnlf_ros.params.plant import MODES, PLANT_NODE, PLANT_SCHEMA
from ibnlf_ros.params.spec import merge

from .dynamics import RRPDynamicsParams

__all__ = ['PlantConfig', 'PLANT_NODE', 'PLANT_SCHEMA', 'MODES']

class PlantConfig:
    """Validated plant parameters, split into model, initial state and run settings.

    Per-joint arrays (effort_limit, disturbance, a joint-space initial state) are sized by
    the model: 3 joints for rrp, the joints of ``joints`` for urdf.
    """

    def __init__(self, values: Mapping[str, object]) -> None:
        v = merge(PLANT_SCHEMA, values, PLANT_NODE)
        self.values = v
        self.model = v['model']
        self.joints = list(v['joints'])
        self.urdf = None
        if self.model == 'urdf':
            self.urdf = read_urdf(v['robot_description'], v['robot_description_file'])
            probe = self.make_dynamics(0.0, check=False)
            self.n = probe.n
            model_limit = probe.effort_limit
        else:
            if len(self.joints) != 3:
                raise ParameterError(f'joints: expected 3 names for the rrp model (q1, q2, q3), '
                                     f'got {self.joints!r}')
            self.n = 3
            model_limit = None
        self.dynamics = RRPDynamicsParams(
            masses=np.array(v['masses'], dtype=float), l1=float(v['l1']), l2=float(v['l2']),
            gravity=float(v['gravity']), friction_viscous=float(v['friction_viscous']),
            friction_coulomb=float(v['friction_coulomb']),
            friction_epsilon=float(v['friction_epsilon']), payload=float(v['payload']),
            mass_scale=float(v['mass_scale']), friction_scale=float(v['friction_scale']))
        self.dt = float(v['dt'])
        self.substeps = int(v['substeps'])
        limit = v['effort_limit'] or (list(model_limit) if model_limit is not None else
                                      [1000.0] * self.n if self.model == 'rrp' else None)
        if limit is None:
            raise ParameterError('effort_limit: the URDF gives no effort limit > 0 for every '
                                 f'joint of {self.joints}; set one per joint')
        self.effort_limit = self._per_joint('effort_limit', limit)
        self.disturbance = self._per_joint('disturbance', v['disturbance'] or [0.0] * self.n)
        self.disturbance_start = float(v['disturbance_start'])
        self.payload_step_time = float(v['payload_step_time'])
        self.payload_step_mass = float(v['payload_step_mass'])
        self.noise = (float(v['noise_position_std']), float(v['noise_velocity_std']))
        self.noise_seed = int(v['noise_seed'])
        self.mode = v['mode']
        self.command_timeout = float(v['command_timeout'])
        self.duration = float(v['duration'])
        self.drop_state_every = int(v['inject_drop_state_every'])
        self.drop_command_every = int(v['inject_drop_command_every'])
        self.state_delay = float(v['inject_state_delay'])

    def _per_joint(self, name: str, value) -> np.ndarray:
        arr = np.array(value, dtype=float)
        if arr.shape != (self.n,):
            raise ParameterError(f'{name} has {arr.size} entries, expected one per joint of the '
                                 f'model: {self.n} ({", ".join(self.joints)})')
        return arr

    @property
    def base_frame(self) -> str:
        return self.values['base_frame'] if self.model == 'urdf' else ''

    def kinematics(self):
        """The arm's kinematics (for the ground-truth end effector): x in base_frame."""
        if self.model == 'rrp':
            return RRPKinematics(self.dynamics.l1)
        from ibnlf_ros.core.kinematics import UrdfKinematics
        if not self.values['base_frame']:
            raise ParameterError('model urdf needs base_frame (the frame ~/end_effector is '
                                 'given in)')
        return UrdfKinematics(self.urdf, self.values['base_frame'], self.values['tip_frame'],
                              self.joints)

    def make_dynamics(self, payload_extra: float = 0.0, payloads=None, check: bool = True):
        """The model integrated: RRPDynamics, or UrdfDynamics of the URDF."""
        if self.model == 'rrp':
            from .dynamics import RRPDynamics
            base = 0.0 if payloads is None else np.asarray(payloads, dtype=float)
            extra = None if payloads is None and payload_extra == 0.0 else base + payload_extra
            return RRPDynamics(self.dynamics, extra)
        from .urdf_dynamics import UrdfDynamics
        v = self.values
        # per-run payloads (Monte Carlo): UrdfDynamics keeps one Pinocchio model per run
        extra = payload_extra + (0.0 if payloads is None
                                 else np.asarray(payloads, dtype=float).reshape(-1))
        return UrdfDynamics(self.urdf, self.joints, v['tip_frame'], gravity=float(v['gravity']),
                            payload=float(v['payload']) + extra,
                            mass_scale=float(v['mass_scale']),
                            friction_scale=float(v['friction_scale']),
                            friction_epsilon=float(v['friction_epsilon']))

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q0, qd0); a task-space initial state goes through IK and J^{-1} (solve)."""
        pos = np.array(self.values['initial_position'], dtype=float)
        vel = np.array(self.values['initial_velocity'], dtype=float)
        if self.values['initial_space'] == 'joint':
            return (self._per_joint('initial_position', pos),
                    self._per_joint('initial_velocity', vel))
        if self.model != 'rrp':
            raise ParameterError('initial_space task needs inverse kinematics, which only the '
                                 'rrp model has: give initial_space joint and a q per joint')
        if pos.shape != (3,) or vel.shape != (3,):
            raise ParameterError(f'initial_position and initial_velocity in task space need 3 '
                                 f'entries, got {pos.tolist()} and {vel.tolist()}')
        kin = RRPKinematics(self.dynamics.l1)
        q0 = kin.ik(pos)
        dq0 = np.linalg.solve(kin.jacobian(q0), vel) if np.any(vel) else np.zeros(3)
        return q0, dq0

