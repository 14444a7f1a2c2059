"""package.xml declares what the package imports, with rosdep keys, so rosdep brings it."""

import ast
import pathlib
import sys
import xml.etree.ElementTree as ElementTree

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Import name -> rosdep key, where they differ (rosdep/python.yaml of ros/rosdistro).
ROSDEP_KEYS = {
    'numpy': 'python3-numpy', 'numba': 'python3-numba', 'torch': 'python3-torch',
    'matplotlib': 'python3-matplotlib',
    'mcap': 'mcap-ros2-support', 'mcap_ros2': 'mcap-ros2-support', 'yaml': 'python3-yaml',
    'pytest': 'python3-pytest', 'hypothesis': 'python3-hypothesis',
    # mcap requires both (its chunk compressions); the log reader decompresses chunks with
    # them itself, to bound the size. rosdep has no key of their own.
    'zstandard': 'mcap-ros2-support', 'lz4': 'mcap-ros2-support',
}
OWN = {'wta_pruner'}
# The offline tools' engine (wta_pruner/workbench/engine.py), optional even for the tools
# (--workers 0 runs without it): tools/requirements.in, not in package.xml (test_fleet).
OPTIONAL_TOOLS = {'distributed', 'dask'}


def imported_modules(paths) -> set:
    """Top-level names of every module imported anywhere in ``paths``."""
    names = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split('.')[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split('.')[0])
    return names - set(sys.stdlib_module_names) - OWN


def declared(*tags) -> set:
    root = ElementTree.parse(ROOT / 'package.xml').getroot()
    return {element.text.strip() for tag in tags for element in root.iter(tag)}


RUNTIME = ('pruner', 'ros')  # the node's folders: what a vehicle installs


def test_the_node_needs_exactly_its_exec_dependencies():
    runtime = imported_modules([path for folder in RUNTIME
                                for path in (ROOT / 'wta_pruner' / folder).rglob('*.py')]
                               + list((ROOT / 'launch').glob('*.py')))
    keys = {ROSDEP_KEYS.get(name, name) for name in runtime}
    assert keys - declared('exec_depend', 'depend') == set()
    # And nothing declared for run time that the node does not import.
    assert declared('exec_depend') - keys == set()


def test_what_only_the_tools_import_is_a_test_dependency():
    tools = imported_modules(list((ROOT / 'wta_pruner').rglob('*.py'))) - OPTIONAL_TOOLS
    keys = {ROSDEP_KEYS.get(name, name) for name in tools}
    assert keys - declared('exec_depend', 'depend', 'test_depend') == set()
    assert {'python3-torch', 'mcap-ros2-support', 'python3-matplotlib'} <= declared(
        'test_depend') - declared('exec_depend')


def test_every_test_import_is_a_declared_dependency():
    tests = {path.stem for path in (ROOT / 'test').glob('*.py')}
    imports = imported_modules((ROOT / 'test').glob('*.py')) - tests
    keys = {ROSDEP_KEYS.get(name, name) for name in imports}
    assert keys - declared('exec_depend', 'depend', 'test_depend') == set()
