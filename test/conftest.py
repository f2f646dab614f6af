"""Shared fixtures. DDS stays on loopback in every test (SPEC section 10)."""

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'


@pytest.fixture(scope='session')
def paper():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('paper')


@pytest.fixture(scope='session')
def tuned():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('tuned')
