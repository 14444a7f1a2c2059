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


def _qualified(base: str, package: str) -> str:
    """'pkg/Type' of a field's complex type as written in a .msg of ``package``."""
    if base == 'Header':
        return 'std_msgs/Header'
    if '/' in base:
        dep_package, dep_name = split_type_name(base)
        return f'{dep_package}/{dep_name}'
    return f'{package}/{base}'


def definition_fields(definition: str, package: str) -> list:
    """
    Return the fields of a .msg text as (type, name), in order; constants skipped.

    Complex types are written 'pkg/Type' (``Header`` is std_msgs'); array and bound
    suffixes stay on the type (``float32[]``, ``string<=8``, ``pkg/Type[3]``); default
    values and comments are left out.
    """
    fields = []
    for line in definition.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2 or '=' in tokens[1] or (len(tokens) > 2 and tokens[2].startswith('=')):
            continue  # a constant, NAME=value
        match = re.match(r'^(.*?)((?:<=\d+)?(?:\[.*\])?)$', tokens[0])
        base, suffix = match.group(1), match.group(2)
        plain = re.sub(r'<=\d+$', '', base)
        if plain not in PRIMITIVE_TYPES:
            base = _qualified(plain, package)
        fields.append((base + suffix, tokens[1]))
    return fields


def field_types(definition: str, package: str) -> list:
    """Complex field types 'pkg/Type' of a .msg text, in order, constants skipped."""
    found = []
    for field_type, _ in definition_fields(definition, package):
        base = re.sub(r'\[.*\]$', '', field_type)
        if re.sub(r'<=\d+$', '', base) not in PRIMITIVE_TYPES:
            found.append(base)
    return found


def schema_sections(text: str, type_name: str) -> dict:
    """Split a ``ros2msg`` schema into {'pkg/Type': fields} for the type and its dependencies."""
    package, name = split_type_name(type_name)
    sections = {}
    parts = re.split(r'^=+[ \t]*$', text, flags=re.MULTILINE)
    for index, part in enumerate(parts):
        section_name, body = f'{package}/{name}', part
        if index > 0:
            header = re.match(r'\s*MSG:\s*(\S+)[^\n]*\n?', part)
            if header is None:
                continue
            section_name = '/'.join(split_type_name(header.group(1)))
            body = part[header.end():]
        sections[section_name] = definition_fields(body, section_name.split('/')[0])
    return sections


def schema_difference(text: str, type_name: str):
    """
    Say how a log's ``ros2msg`` schema of ``type_name`` differs from the installed type.

    Return None when every type both schemas describe has the same fields (names and
    types, in order; comments, defaults and constants aside), else a short text naming
    the first difference. UnknownMessageType when the type is not installed.
    """
    logged = schema_sections(text, type_name)
    installed = schema_sections(ros2msg_schema(full_type_name(type_name)), type_name)
    for section, fields in installed.items():
        if section not in logged or logged[section] == fields:
            continue
        theirs = logged[section]
        for position, (ours, other) in enumerate(zip(fields, theirs)):
            if ours != other:
                return (f'{section} field {position + 1} is {" ".join(other)} in the log, '
                        f'{" ".join(ours)} installed')
        return (f'{section} has {len(theirs)} fields in the log, {len(fields)} installed')
    return None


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
