"""pep257 docstring conventions with the ament configuration."""

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCES = ['wta_pruner', 'test', 'tools', 'launch', 'setup.py']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    from ament_pep257.main import main
    rc = main(argv=[str(ROOT / path) for path in SOURCES])
    assert rc == 0, 'Found code style errors / warnings'
