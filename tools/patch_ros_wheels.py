"""
Point the ROS wheels' exported CMake files at this venv's Python.

The rosidl wheels were built on a manylinux image; their exported
``export_*__rosidl_generator_pyExport.cmake`` files name that image's Python include
dir and numpy include dir, and CMake refuses a target that includes a missing path.
See ../shared/docs/ros2-from-pypi.md.
"""

import pathlib
import sys
import sysconfig

import numpy

WHEEL_PYTHON_INCLUDE = '/opt/python/cp311-cp311/include/python3.11'
WHEEL_NUMPY_INCLUDE = '/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include'


def main(venv: str) -> int:
    """Rewrite the two wheel-build paths in every exported CMake file of the venv."""
    replacements = {
        WHEEL_NUMPY_INCLUDE: numpy.get_include(),
        WHEEL_PYTHON_INCLUDE: sysconfig.get_paths()['include'],
    }
    patched = 0
    for path in pathlib.Path(venv, 'share').glob('*/cmake/*.cmake'):
        text = path.read_text()
        new_text = text
        for old, new in replacements.items():
            new_text = new_text.replace(old, new)
        if new_text != text:
            path.write_text(new_text)
            patched += 1
    print(f'patch_ros_wheels: rewrote {patched} exported CMake files', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1]))
