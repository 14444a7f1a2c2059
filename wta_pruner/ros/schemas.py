"""
Message types by name, and their rosbag2 ``ros2msg`` schemas built from the .msg files.

The installed ``.msg`` files (``share/<pkg>/msg/<Type>.msg``, found through the ament
index) are the single source of truth: the schema text stored in MCAP logs is the
type's own file followed by every dependency once, depth first, each after a line of
80 ``=`` and ``MSG: pkg/Type``, as rosbag2's MCAP storage writes it.
"""

import functools
import importlib
import json
import os
import re

from ament_index_python.packages import get_package_share_directory

PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring', 'time', 'duration',
})
SCHEMA_SEPARATOR = '=' * 80
OUR_PACKAGE = 'wta_pruner_msgs'


class UnknownMessageType(ValueError):
    """A type name that does not name an installed ROS message type."""


def split_type_name(type_name: str) -> tuple:
    """('pkg', 'Type') of 'pkg/msg/Type' or 'pkg/Type'."""
    parts = type_name.split('/')
    if len(parts) == 3 and parts[1] == 'msg':
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise UnknownMessageType(f'not a message type name: {type_name!r} (want pkg/msg/Type)')


def full_type_name(type_name: str) -> str:
    """'pkg/msg/Type' for 'pkg/Type' or 'pkg/msg/Type'."""
    package, name = split_type_name(type_name)
    return f'{package}/msg/{name}'


def message_class(type_name: str):
    """Import the Python class of a type such as 'wta_pruner_msgs/msg/ForecastArray'."""
    package, name = split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f'{package}.msg'), name)
    except (ImportError, AttributeError) as error:
        raise UnknownMessageType(f'message type {type_name!r} is not installed '
                                 f'({error})') from error


def type_name_of(message_or_class) -> str:
    """'pkg/msg/Type' of a message instance or class."""
    cls = message_or_class if isinstance(message_or_class, type) else type(message_or_class)
    package = cls.__module__.split('.')[0]
    return f'{package}/msg/{cls.__name__}'


def _interface_file(type_name: str, suffix: str) -> str:
    package, name = split_type_name(type_name)
    try:
        share = get_package_share_directory(package)
    except Exception as error:  # PackageNotFoundError, or a missing ament index
        raise UnknownMessageType(f'package {package!r} of {type_name!r} is not in the ament '
                                 f'index (is AMENT_PREFIX_PATH set?)') from error
    path = os.path.join(share, 'msg', name + suffix)
    if not os.path.isfile(path):
        raise UnknownMessageType(f'no {path} for {type_name!r}')
    return path


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Read the text of the type's installed .msg file."""
    with open(_interface_file(type_name, '.msg'), encoding='utf-8') as stream:
        return stream.read()


def field_types(definition: str, package: str) -> list:
    """Complex field types 'pkg/Type' of a .msg text, in order, constants skipped."""
    found = []
    for line in definition.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2 or '=' in tokens[1] or (len(tokens) > 2 and tokens[2].startswith('=')):
            continue  # a constant, NAME=value
        base = re.sub(r'\[.*\]$', '', tokens[0])
        base = re.sub(r'<=\d+$', '', base)
        if base in PRIMITIVE_TYPES:
            continue
        if base == 'Header':
            found.append('std_msgs/Header')
        elif '/' in base:
            dep_package, dep_name = split_type_name(base)
            found.append(f'{dep_package}/{dep_name}')
        else:
            found.append(f'{package}/{base}')
    return found


@functools.lru_cache(maxsize=None)
def ros2msg_schema(type_name: str) -> str:
    """Build the rosbag2 ``ros2msg`` schema text of ``type_name`` with its dependencies."""
    package, _ = split_type_name(type_name)
    root = message_definition(type_name)
    seen = set()
    ordered = []

    def visit(definition: str, definition_package: str) -> None:
        for dependency in field_types(definition, definition_package):
            if dependency in seen:
                continue
            seen.add(dependency)
            text = message_definition(dependency)
            ordered.append((dependency, text))
            visit(text, split_type_name(dependency)[0])

    visit(root, package)
    parts = [root.rstrip('\n')]
    for dependency, text in ordered:
        parts.append(f'{SCHEMA_SEPARATOR}\nMSG: {dependency}\n{text.rstrip(chr(10))}')
    return '\n'.join(parts) + '\n'


def schema_layout(schema_text: str) -> tuple:
    """Return a ``ros2msg`` schema's field and constant lines, comments and spacing dropped."""
    lines = (' '.join(line.split('#', 1)[0].split()) for line in schema_text.splitlines())
    return tuple(line for line in lines if line)


def layout_problem(type_name: str, schema_text: str) -> str:
    """
    Say how a log's schema of one of our types differs from the installed one, or ''.

    Only the fields count (comments may differ); types of other packages are not checked.
    """
    if split_type_name(type_name)[0] != OUR_PACKAGE:
        return ''
    try:
        installed = schema_layout(ros2msg_schema(full_type_name(type_name)))
    except UnknownMessageType:
        return ''
    logged = schema_layout(schema_text)
    if logged == installed:
        return ''
    if 'float32[] positions' in logged and 'float32[] offsets' in installed:
        return (f'{full_type_name(type_name)} of the old layout (positions in the frame, '
                'float32); this version reads offsets from current_pose: write the log '
                'again with this version (wta_pruner simulate, forecast)')
    return (f'{full_type_name(type_name)} of another layout than the installed '
            'wta_pruner_msgs: write the log again with this version')


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """Return the RIHS01 type hash of ``type_name`` from its installed description."""
    try:
        path = _interface_file(type_name, '.json')
    except UnknownMessageType:
        return ''
    with open(path, encoding='utf-8') as stream:
        description = json.load(stream)
    wanted = full_type_name(type_name)
    for entry in description.get('type_hashes', []):
        if entry.get('type_name') == wanted:
            return entry.get('hash_string', '')
    return ''
