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
}
OWN = {'wta_pruner'}
# The offline tools' engine (wta_pruner/workbench/engine.py): tools/requirements.txt, never
# a dependency of the node, so not an exec_depend (test_fleet checks the node never loads it).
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


def test_every_runtime_import_is_an_exec_dependency():
    runtime = imported_modules(list((ROOT / 'wta_pruner').rglob('*.py'))
                               + list((ROOT / 'launch').glob('*.py'))) - OPTIONAL_TOOLS
    keys = {ROSDEP_KEYS.get(name, name) for name in runtime}
    assert keys - declared('exec_depend', 'depend') == set()
    # And nothing declared that no code imports.
    assert declared('exec_depend') - keys == set()


def test_every_test_import_is_a_declared_dependency():
    tests = {path.stem for path in (ROOT / 'test').glob('*.py')}
    imports = imported_modules((ROOT / 'test').glob('*.py')) - tests
    keys = {ROSDEP_KEYS.get(name, name) for name in imports}
    assert keys - declared('exec_depend', 'depend', 'test_depend') == set()
