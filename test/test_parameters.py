"""The parameter table is the one source: the node, the params file and the README agree."""

import pathlib

from rcl_interfaces.msg import ParameterType
from wta_pruner.ros import parameters
import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_config_file_is_the_table():
    text = (ROOT / 'config' / 'wta_pruner.yaml').read_text()
    assert text == parameters.params_yaml(), (
        'config/wta_pruner.yaml differs from the table: wta_pruner parameters '
        '> config/wta_pruner.yaml')
    values = yaml.safe_load(text)['wta_pruner']['ros__parameters']
    assert values == parameters.defaults()
    assert all(type(values[name]) is type(default)
               for name, default in parameters.defaults().items())


def test_readme_table_is_the_table():
    readme = (ROOT / 'README.md').read_text()
    assert parameters.markdown_table() in readme, (
        'the README parameter table differs from the table: wta_pruner parameters '
        '--format markdown')


def test_descriptors_carry_type_range_and_read_only():
    specs = {spec.name: spec for spec in parameters.parameter_specs()}
    num_modes = parameters.descriptor(specs['num_modes'])
    assert num_modes.type == ParameterType.PARAMETER_INTEGER and not num_modes.read_only
    assert (num_modes.integer_range[0].from_value, num_modes.integer_range[0].to_value) == (
        1, 1024)
    distance = parameters.descriptor(specs['nms_distance_m'])
    assert distance.floating_point_range[0].to_value == 1000.0
    assert parameters.descriptor(specs['qos_depth']).read_only
    assert 'One of: greedy, nms, merge, aggregate, auto.' in parameters.descriptor(
        specs['selection']).description
    assert parameters.check_value(specs['selection'], 'top5') == (
        "selection must be one of greedy, nms, merge, aggregate, auto; got 'top5'")
    assert parameters.check_value(specs['selection'], 'nms') is None
    assert parameters.check_value(specs['input_type'], 'predicted_objects') is None


def test_the_node_declares_exactly_the_table(ros_context):
    from wta_pruner.ros.node import WtaPrunerNode
    node = WtaPrunerNode(context=ros_context)
    try:
        for spec in parameters.parameter_specs():
            assert node.get_parameter(spec.name).value == spec.default
            expected = parameters.descriptor(spec)
            expected.name = spec.name
            assert node.describe_parameter(spec.name) == expected, spec.name
        from rclpy.parameter import Parameter
        results = node.set_parameters([Parameter('selection', value='top5'),
                                       Parameter('num_modes', value=0),
                                       Parameter('qos_depth', value=5)])
        assert [r.successful for r in results] == [False, False, False]
        assert results[0].reason == (
            "selection must be one of greedy, nms, merge, aggregate, auto; got 'top5'")
    finally:
        node.destroy_node()
