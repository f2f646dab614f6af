"""Where the tests find the repository and their data, wherever a test file sits."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / 'test' / 'data'
REFERENCE_BAGS = DATA / 'reference-bags'
