"""The box under actuator limits through the real nodes (issue 11, docs/history.md): inside the
feasible set a disturbance and a payload step leave it intact; outside it, `demo` says so and exits
4."""

import json
import subprocess

import pytest
import yaml
from rosutil import LIB, new_domain, ros_env

from ibnlf_ros.scenario import load_scenario

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _demo(tmp_path, scenario, duration):
    env = ros_env(tmp_path, new_domain())
    return subprocess.run([str(LIB / 'demo'), '--scenario', str(scenario), '--out',
                           str(tmp_path / 'out'), '--duration', str(duration)],
                          capture_output=True, text=True, env=env, timeout=600,
                          start_new_session=True)


def test_a_disturbance_and_a_payload_step_inside_the_feasible_set_keep_the_box(tmp_path):
    """25 N on the prismatic joint from t = 1 s (limits 100) and +0.5 kg at t = 2 s."""
    d = yaml.safe_load(load_scenario('limits-25N').path.read_text())
    d['/**']['ros__parameters']['scenario'] = 'limits-25N-payload'
    d['plant']['ros__parameters'].update(payload_step_time=2.0, payload_step_mass=0.5)
    path = tmp_path / 'limits-25N-payload.yaml'
    path.write_text(yaml.safe_dump(d))
    r = _demo(tmp_path, path, 4.0)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    m = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert m['violations'] == 0 and max(m['max_abs_x_over_kc']) < 1.0
    assert 'LEFT THE BOX' not in r.stderr


def test_outside_the_feasible_set_the_demo_reports_leaving_the_box_and_exits_4(tmp_path):
    """110 N against a limit of 100 on the prismatic joint: no law can hold it; reported."""
    r = _demo(tmp_path, 'limits-110N', 3.0)
    assert r.returncode == 4, r.stdout[-3000:] + r.stderr[-3000:]
    assert 'LEFT THE BOX' in r.stderr
    m = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert m['violations'] > 0
    log = (tmp_path / 'out' / 'logs' / 'controller.log').read_text()
    assert 'bound reached' in log and 'shortfall' in log
