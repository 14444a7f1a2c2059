"""flake8 with the ament configuration (99 columns, google import order)."""

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCES = ['wta_pruner', 'test', 'tools', 'launch', 'setup.py']


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    # In a process of its own: flake8 forks its workers, and a fork of this process,
    # where earlier tests left DDS threads running, can hang on a lock one of them held.
    result = subprocess.run(
        [sys.executable, '-c', 'import sys; from ament_flake8.main import main; '
         'sys.exit(main())'] + [str(ROOT / path) for path in SOURCES],
        capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f'code style errors:\n{result.stdout}\n{result.stderr}'
