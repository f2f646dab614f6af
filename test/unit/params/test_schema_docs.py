"""One schema per node, and everything derived from it stays in sync: the defaults files in
config/, the README tables, and the ROS declarations."""


import pytest
import yaml
from repo import ROOT

from ibnlf_ros.params import schemas
from ibnlf_ros.params.spec import ParamSpec, to_markdown, to_yaml, validate
from ibnlf_ros.scenario import flatten


@pytest.mark.parametrize('node', list(schemas()))
def test_defaults_file_is_generated_from_the_schema(node):
    path = ROOT / 'config' / f'{node}.yaml'
    assert path.read_text() == to_yaml(schemas()[node], node), \
        f'regenerate: python -m ibnlf_ros.params {node} > config/{node}.yaml'
    values = flatten(yaml.safe_load(path.read_text())[node]['ros__parameters'])
    assert validate(schemas()[node], values) == []
    # floats stay floats (ROS reads 5 as an integer)
    for spec in schemas()[node]:
        if spec.type == 'double':
            assert isinstance(values[spec.name], float), spec.name


@pytest.mark.parametrize('node', list(schemas()))
def test_readme_parameter_table_is_generated_from_the_schema(node):
    assert to_markdown(schemas()[node]) in (ROOT / 'docs' / 'parameters.md').read_text(), \
        f'regenerate the table in docs/parameters.md: python -m ibnlf_ros.params --markdown {node}'


def test_schema_rejects_a_bad_default():
    with pytest.raises(ValueError, match='default of x: expected length 3, got length 2'):
        ParamSpec('x', 'double_array', [1.0, 2.0], 'x', length=3)


def test_every_docs_page_the_code_cites_exists():
    """Code and tests cite docs/<page>.md; each must be a file of the repository."""
    import re
    import subprocess
    files = subprocess.run(['git', 'ls-files', '*.py', '*.c', 'benchmarks/run'], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    cited = {m for f in files for m in re.findall(r'docs/[\w.-]+\.md', (ROOT / f).read_text())}
    assert cited, 'no citation found: the pattern is wrong'
    missing = sorted(c for c in cited if not (ROOT / c).is_file())
    assert not missing, f'cited but not in the repository: {missing}'


def test_the_docs_links_resolve():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'check-doc-links'), str(ROOT)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
