"""
The node's parameters, declared once: name, type, default, range, when it may change, text.

Everything else comes from :func:`parameter_specs`: the node's descriptors and checks
(:func:`descriptor`, :func:`check_value`), ``config/wta_pruner.yaml``
(:func:`params_yaml`) and the README's parameter table (:func:`markdown_table`);
``wta_pruner parameters --format yaml|markdown`` prints either, and
``test/test_parameters.py`` fails when the files differ from the table.
"""

from dataclasses import dataclass
import textwrap
from typing import Optional, Tuple

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.selection import AUTO_KERNELS, KERNEL_CHOICES

NODE_NAME = 'wta_pruner'
FORECAST_ARRAY = 'forecast_array'
PREDICTED_OBJECTS = 'predicted_objects'
INTERFACE_NAMES = (FORECAST_ARRAY, PREDICTED_OBJECTS)
# AgentForecast.agent_type order: UNKNOWN, VEHICLE, PEDESTRIAN, CYCLIST.
CLASS_NAMES = ('unknown', 'vehicle', 'pedestrian', 'cyclist')


class ConfigurationError(Exception):
    """A parameter value the node cannot start with; the message is one line."""


_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: its type is its default's; ``read_only`` ones are set at start only."""

    name: str
    default: object
    description: str
    minimum: Optional[float] = None  # with maximum: the range rclpy enforces
    maximum: Optional[float] = None
    choices: Optional[Tuple[str, ...]] = None  # the values a string may take
    read_only: bool = False

    @property
    def type(self) -> int:  # noqa: A003 (the name rcl_interfaces gives it)
        """Return the rcl_interfaces ParameterType of the parameter."""
        return _TYPES[type(self.default)]

    def range_text(self) -> str:
        """Return the range as the README shows it: '1..1024', 'greedy, nms', or ''."""
        if self.choices is not None:
            return ', '.join(self.choices)
        if self.minimum is None:
            return ''
        return f'{_number(self.minimum)}..{_number(self.maximum)}'


def _number(value) -> str:
    return str(value) if isinstance(value, int) else f'{value:g}'


def parameter_specs() -> Tuple[ParameterSpec, ...]:
    """
    Return every parameter of the node, in the order it declares them.

    The selection methods are the registry's as they stand when called, so a method
    registered by a plugin is a value of ``selection`` too.
    """
    methods = registry.methods()
    chain = ', '.join(registry.preference())
    return (
        ParameterSpec(
            'selection', registry.MERGE,
            'How each agent is pruned: '
            + ', '.join(f'{m.name} ({m.description})' for m in methods)
            + f', auto (the best of {chain} whose predicted cost fits latency_budget_ms).',
            choices=registry.selections()),
        ParameterSpec('num_modes', 6, 'M, the modes kept per agent. Agents with K <= M pass '
                      'through sorted.', 1, 1024),
        ParameterSpec('nms_distance_m', 2.5, 'NMS threshold on final-waypoint distance, '
                      'metres; a mode strictly closer than this to a kept one is '
                      'suppressed. Also seeds merge.', 0.0, 1000.0),
        *(ParameterSpec(f'nms_distance_{name}_m', -1.0,
                        f'NMS (and merge-seeding) distance for agent_type {name.upper()}, '
                        'metres; negative: nms_distance_m.'
                        + (' Other agent_type values count as unknown.'
                           if name == 'unknown' else ''), -1.0, 1000.0)
          for name in CLASS_NAMES),
        ParameterSpec('min_probability', 0.0, 'Drop kept modes whose renormalised '
                      'probability is below this (never the most probable one) and '
                      'renormalise again; the output num_modes says how many are left. '
                      '0: off.', 0.0, 1.0),
        ParameterSpec('merge_max_iterations', 10, 'Most K-means iterations per message for '
                      'merge.', 1, 1000),
        ParameterSpec('merge_kernels', AUTO_KERNELS, 'The passes merge and aggregate run: '
                      'numpy (no compiler loaded), or compiled (numba: some 4.5x faster at 64 '
                      'agents of K = 64, T = 80, and some 110 MB more resident without an '
                      'EM head, whose kernels load numba anyway); auto: compiled when the '
                      'node starts with em_head_path set, numpy otherwise. Decided at '
                      'start: a head loaded later changes nothing.',
                      choices=(AUTO_KERNELS,) + KERNEL_CHOICES, read_only=True),
        ParameterSpec('latency_budget_ms', 0.0, 'Deadline per message, received to '
                      'published, ms; 0: none. Under a budget a method whose predicted '
                      'cost does not fit falls back (merge, nms, greedy) and merge stops '
                      'between iterations when time runs out (docs/latency-budget.md).',
                      0.0, 10000.0),
        ParameterSpec('em_head_path', '', 'Folder written by wta_pruner fit-em; empty: no '
                      'rescoring. Validated on load; a bad one is refused with the reason '
                      'and the previous head stays.'),
        ParameterSpec('strict', False, 'Reject agents whose K, T or time step does not fit '
                      'the EM head, instead of passing them on with their own weights.'),
        ParameterSpec('max_agents', 256, 'Agents pruned per message; the ones after these '
                      'are rejected (too_many_agents).', 1, 100000),
        ParameterSpec('max_input_modes', 128, 'Largest K an agent may have; more is rejected '
                      '(too_many_modes).', 1, 100000),
        ParameterSpec('max_mode_steps', 16384, 'Largest K * T an agent may have; more is '
                      'rejected (too_many_points).', 1, 10000000),
        ParameterSpec('publish_markers', True, 'Publish ~/output/markers (only built while '
                      'somebody subscribes).'),
        ParameterSpec('input_type', FORECAST_ARRAY, 'What the node subscribes to: '
                      'forecast_array (wta_pruner_msgs/ForecastArray on ~/input/forecasts) '
                      'or predicted_objects (autoware_perception_msgs/PredictedObjects on '
                      '~/input/objects).', choices=INTERFACE_NAMES, read_only=True),
        ParameterSpec('output_type', FORECAST_ARRAY, 'What the node publishes: '
                      'forecast_array (on ~/output/forecasts) or predicted_objects (on '
                      '~/output/objects).', choices=INTERFACE_NAMES, read_only=True),
        ParameterSpec('qos_depth', 1, 'Keep-last depth of the forecast and marker '
                      'publications.', 1, 1000, read_only=True),
        ParameterSpec('input_queue_depth', 3, 'Keep-last depth of the forecast '
                      'subscription: inputs that may wait while one is pruned. Inputs '
                      'lost before the node took them count as messages_skipped.', 1, 1000,
                      read_only=True),
        ParameterSpec('diagnostics_period_s', 1.0, 'Period of the /diagnostics report, '
                      'seconds.', 0.05, 60.0, read_only=True),
        ParameterSpec('diagnostics_error_periods', 10, 'Reports in a row in which input '
                      'came and nothing was published before /diagnostics goes from WARN '
                      '(from the first such report) to ERROR; the first output makes it OK.',
                      1, 100000),
    )


def defaults() -> dict:
    """Return name: default of every parameter."""
    return {spec.name: spec.default for spec in parameter_specs()}


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """Return the ParameterDescriptor rclpy declares and enforces (type, range, read-only)."""
    text = spec.description
    if spec.choices is not None:
        text += f' One of: {", ".join(spec.choices)}.'
    result = ParameterDescriptor(description=text, type=spec.type, read_only=spec.read_only)
    if spec.minimum is not None and spec.type == ParameterType.PARAMETER_INTEGER:
        result.integer_range = [IntegerRange(from_value=int(spec.minimum),
                                             to_value=int(spec.maximum), step=1)]
    elif spec.minimum is not None:
        result.floating_point_range = [FloatingPointRange(
            from_value=float(spec.minimum), to_value=float(spec.maximum), step=0.0)]
    return result


def check_value(spec: ParameterSpec, value) -> Optional[str]:
    """Return why ``value`` is refused beyond what the descriptor enforces, or None."""
    if spec.choices is not None and value not in spec.choices:
        return f'{spec.name} must be one of {", ".join(spec.choices)}; got {value!r}'
    return None


def _yaml_value(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value) if value == '' else value
    return repr(value)


def params_yaml(node_name: str = NODE_NAME) -> str:
    """Return ``config/wta_pruner.yaml``: every default, each after its description."""
    lines = ['# Defaults of the wta_pruner node, from its parameter table',
             '# (wta_pruner/ros/parameters.py; `wta_pruner parameters` writes this',
             '# file).',
             '# Load with',
             '#   ros2 run wta_pruner wta_pruner_node --ros-args --params-file '
             'config/wta_pruner.yaml',
             '# or through launch/wta_pruner.launch.py.',
             f'{node_name}:', '  ros__parameters:']
    for spec in parameter_specs():
        text = spec.description + (' Read only.' if spec.read_only else '')
        if spec.range_text():
            text += f' Range: {spec.range_text()}.'
        lines += ['    # ' + line for line in textwrap.wrap(text, 84, break_on_hyphens=False)]
        lines.append(f'    {spec.name}: {_yaml_value(spec.default)}')
    return '\n'.join(lines) + '\n'


def markdown_table() -> str:
    """Return the README's parameter table."""
    rows = ['| parameter | default | range | changes | description |',
            '|---|---|---|---|---|']
    for spec in parameter_specs():
        default = f'`{spec.default}`' if isinstance(spec.default, str) and spec.default \
            else ("''" if spec.default == '' else _yaml_value(spec.default))
        rows.append(f'| `{spec.name}` | {default} | {spec.range_text()} | '
                    f'{"start only" if spec.read_only else "run time"} | '
                    f'{spec.description} |')
    return '\n'.join(rows) + '\n'
