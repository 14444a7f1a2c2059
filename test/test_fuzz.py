"""
Seeded, bounded fuzzing of everything that takes bytes or values from outside.

The node's processing over random legal and borderline messages, the CDR reader
against rclpy, and damaged logs through every command that reads logs.
"""

from collections import Counter
import contextlib
import io

from hypothesis import given, HealthCheck, settings, strategies as st
from node_helpers import assert_planner_ready, CapturedNode
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from test_forecast_cdr import random_message, write_cdr
import torch

from wta_pruner.cli.main import main
from wta_pruner.pruner.em_head import HeadConfig, save_head
from wta_pruner.pruner.validation import MAX_AGENT_ID_BYTES, MAX_TIME_STEP_S
from wta_pruner.ros import forecast_cdr
from wta_pruner.ros.conversions import agent_forecast, duration_from_ns, pose_from_xy_heading
from wta_pruner.ros.forecast_cdr import CdrError, decode_forecast_array
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench.head_model import ProbabilityHead
from wta_pruner_msgs.msg import ForecastArray

HEAD_MODES, HEAD_STEPS, HEAD_STEP_S = 8, 4, 0.5


@pytest.fixture(scope='module')
def head_folder(tmp_path_factory):
    torch.manual_seed(3)
    head = ProbabilityHead(HeadConfig(num_modes=HEAD_MODES, num_steps=HEAD_STEPS,
                                      step_s=HEAD_STEP_S))
    for parameter in head.parameters():
        torch.nn.init.normal_(parameter, std=0.5)
    folder = str(tmp_path_factory.mktemp('fuzz') / 'head')
    save_head(head.to_head(), folder)
    return folder


@st.composite
def legal_agents(draw, index):
    """One legal agent forecast, often of the head's shape, with borderline values."""
    fits_head = draw(st.booleans())
    modes = HEAD_MODES if fits_head else draw(st.integers(1, 12))
    steps = HEAD_STEPS if fits_head else draw(st.integers(1, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    scale = draw(st.sampled_from([1e-3, 1.0, 1e3, 1e20]))
    origin = draw(st.sampled_from([0.0, 5e6, -1e7]))  # map coordinates (UTM northings)
    positions = origin + scale * np.cumsum(rng.normal(size=(modes, steps, 2)), axis=1)
    weights = draw(st.sampled_from(['dirichlet', 'zeros', 'some zeros', 'tiny', 'huge',
                                    'equal']))
    probabilities = {
        'dirichlet': lambda: rng.dirichlet(np.ones(modes)),
        'zeros': lambda: np.zeros(modes),
        'some zeros': lambda: rng.random(modes) * (rng.random(modes) < 0.5),
        'tiny': lambda: rng.random(modes) * 1e-38,
        'huge': lambda: rng.random(modes) * 1e30,
        'equal': lambda: np.ones(modes),
    }[weights]()
    covariances = None
    if draw(st.booleans()):
        sigma = draw(st.sampled_from([1e-6, 1.0, 1e20]))
        covariances = np.stack([sigma * rng.uniform(0.5, 2.0, (modes, steps)),
                                sigma * rng.uniform(0.5, 2.0, (modes, steps)),
                                rng.uniform(-0.99, 0.99, (modes, steps))], axis=-1)
    # Legal time steps: the head's, 0.1 s, or anything from 1 ns to the 60 s limit.
    step_ns = draw(st.sampled_from([int(1e9 * HEAD_STEP_S), int(1e8),
                                    draw(st.integers(1, int(MAX_TIME_STEP_S * 1e9)))]))
    pose = pose_from_xy_heading(origin + rng.normal(), origin + rng.normal(),
                                rng.uniform(-4.0, 4.0))
    return agent_forecast(draw(agent_ids(index)), draw(st.integers(0, 3)), pose,
                          duration_from_ns(step_ns), positions, probabilities, covariances)


@st.composite
def agent_ids(draw, index, min_bytes=0, max_bytes=MAX_AGENT_ID_BYTES):
    """Draw a unique id of ``min_bytes`` to ``max_bytes`` UTF-8 bytes, no NUL."""
    prefix = f'{index}:'
    text = draw(st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\0'),
                        max_size=max_bytes))
    encoded = (prefix + text).encode('utf-8')
    while len(encoded) < min_bytes:
        encoded += encoded or b'x'
    return encoded[:max_bytes].decode('utf-8', errors='ignore')


@st.composite
def legal_messages(draw):
    count = draw(st.integers(0, 5))
    msg = ForecastArray(agents=[draw(legal_agents(index)) for index in range(count)])
    msg.header.frame_id = 'map'
    return msg


@pytest.mark.parametrize('with_head', [False, True])
def test_the_node_answers_every_legal_message_with_planner_ready_modes(ros_context, head_folder,
                                                                       with_head):
    parameters = {'em_head_path': head_folder} if with_head else {}
    node = CapturedNode(ros_context, **parameters)
    try:
        @settings(max_examples=120, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(msg=legal_messages(), selection=st.sampled_from(['greedy', 'nms', 'merge']),
               num_modes=st.integers(1, 10))
        def check(msg, selection, num_modes):
            assert all(r.successful for r in node.node.set_parameters([
                Parameter('selection', value=selection), Parameter('num_modes', value=num_modes)]))
            output = node.prune(msg)
            assert_planner_ready(output)
            assert [a.agent_id for a in output.agents] == [a.agent_id for a in msg.agents]
            for sent, kept in zip(msg.agents, output.agents):
                assert kept.num_modes == min(num_modes, sent.num_modes)
                if selection != 'merge':  # kept input modes: their offsets, bit for bit
                    modes = np.frombuffer(sent.offsets, np.float32).reshape(
                        sent.num_modes, -1).view(np.uint32)
                    for mode in np.frombuffer(kept.offsets, np.float32).reshape(
                            kept.num_modes, -1).view(np.uint32):
                        assert (modes == mode).all(axis=1).any()
            assert node.diagnostics()['exceptions'] == '0'
        check()
        values = node.diagnostics()
        assert values['agents_rejected'] == '0' and values['messages_failed'] == '0'
        if with_head:
            assert int(values['agents_rescored']) > 0
    finally:
        node.node.destroy_node()


@st.composite
def illegal_agents(draw, index):
    """Draw a legal agent made illegal by its time step or by an id beyond the limit."""
    agent = draw(legal_agents(index))
    kind = draw(st.sampled_from(['negative', 'zero', 'nanosec', 'too long', 'long id']))
    sec, nanosec = {'negative': (-draw(st.integers(1, 2 ** 31)), 0), 'zero': (0, 0),
                    'nanosec': (draw(st.integers(0, 100)),
                                draw(st.integers(10 ** 9, 2 ** 32 - 1))),
                    'too long': (draw(st.integers(61, 2 ** 31 - 1)), 0),
                    'long id': (0, 100_000_000)}[kind]
    agent.time_step.sec, agent.time_step.nanosec = sec, nanosec
    if kind == 'long id':
        agent.agent_id = draw(agent_ids(index, MAX_AGENT_ID_BYTES + 1, 4 * MAX_AGENT_ID_BYTES))
        return agent, 'agent_id_too_long'
    return agent, 'invalid_time_step'


def test_the_node_rejects_every_illegal_time_step_and_long_id_by_name(ros_context):
    node = CapturedNode(ros_context)
    try:
        @settings(max_examples=60, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(legal=legal_agents(0), illegal=st.lists(
            st.integers(1, 10 ** 6).flatmap(illegal_agents), min_size=1, max_size=4))
        def check(legal, illegal):
            for number, (agent, _) in enumerate(illegal):  # unique ids: no duplicate_agent_id
                agent.agent_id = f'#{number}' + agent.agent_id
            before = dict(node.diagnostics())
            msg = ForecastArray(agents=[legal] + [agent for agent, _ in illegal])
            msg.header.frame_id = 'map'
            output = node.prune(msg)
            assert_planner_ready(output)
            assert [a.agent_id for a in output.agents] == [legal.agent_id]
            after = node.diagnostics()
            for reason in ('invalid_time_step', 'agent_id_too_long'):
                expected = sum(1 for _, why in illegal if why == reason)
                assert int(after[f'rejected_{reason}']) - int(before[f'rejected_{reason}']) \
                    == expected, reason
            assert after['exceptions'] == '0'
        check()
    finally:
        node.node.destroy_node()


def mutations(data: bytes, rng: np.random.Generator, count: int):
    """
    Yield damaged copies: flipped bytes, absurd or small counts, cuts and extensions.

    Counts are written in the message's byte order (plain CDR: 00 00 is big-endian).
    """
    order = 'big' if data[:2] == b'\x00\x00' else 'little'
    for index in range(count):
        damaged = bytearray(data)
        kind = index % 4
        if kind == 0:
            for _ in range(rng.integers(1, 4)):
                damaged[rng.integers(2, len(damaged))] = rng.integers(0, 256)
        elif kind == 1:  # a count or length field: small, zero or huge
            offset = 4 + 4 * rng.integers(0, (len(damaged) - 8) // 4)
            value = int(rng.choice([0, 1, 2, 3, 5, 255, 2 ** 31, 2 ** 32 - 1]))
            damaged[offset:offset + 4] = value.to_bytes(4, order)
        elif kind == 2:
            damaged = damaged[:rng.integers(0, len(damaged))]
        else:
            damaged += bytes(rng.integers(0, 256, rng.integers(1, 9), dtype=np.uint8))
        yield bytes(damaged)


def same_message(ours, theirs) -> bool:
    if (ours.header.stamp != (theirs.header.stamp.sec, theirs.header.stamp.nanosec)
            or ours.header.frame_id != theirs.header.frame_id
            or ours.selection != theirs.selection or len(ours.agents) != len(theirs.agents)):
        return False
    for got, sent in zip(ours.agents, theirs.agents):
        p, q = sent.current_pose.position, sent.current_pose.orientation
        if ((got.agent_id, got.agent_type, got.num_modes, got.num_steps, got.time_step)
                != (sent.agent_id, sent.agent_type, sent.num_modes, sent.num_steps,
                    (sent.time_step.sec, sent.time_step.nanosec))):
            return False
        if got.current_pose != ((p.x, p.y, p.z), (q.x, q.y, q.z, q.w)) and not any(
                np.isnan([p.x, p.y, p.z, q.x, q.y, q.z, q.w])):
            return False
        for name in ('offsets', 'covariances', 'probabilities'):
            theirs_values = np.frombuffer(getattr(sent, name), dtype=np.float32)
            if getattr(got, name).tobytes() != theirs_values.tobytes():
                return False
    return True


@contextlib.contextmanager
def c_stderr(captured: list):
    """Capture what C code writes to file descriptor 2 into ``captured``."""
    import os
    import tempfile
    with tempfile.TemporaryFile() as sink:
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            captured.append(sink.read().decode(errors='replace'))


def rclpy_reads(data: bytes, message_class) -> tuple:
    """Return rclpy's message of ``data`` (None: refused), and whether it warned of a count."""
    warnings = []
    with c_stderr(warnings):
        try:
            theirs = deserialize_message(data, message_class)
        except Exception:
            theirs = None
    # rclpy's generated code ignores a nested message's failure on a count past the end
    # and reads on from there: a garbled message.
    return theirs, 'sequence size exceeds remaining buffer' in warnings[0]


def compare_with_rclpy(payloads, message_class, decode, same, outcomes: Counter) -> None:
    """
    Decode damaged plain CDR with ``decode`` and with rclpy; count in ``outcomes``.

    Either byte order (outcomes of big-endian bytes are counted as 'big-endian ...').
    Both read the same message (``same(ours, theirs)``), or both refuse, or rclpy reads
    a sequence past the end (and garbles the rest) where ``decode`` refuses with CdrError;
    anything else fails. Another encapsulation is refused by name.
    """
    for damaged in payloads:
        kind = damaged[:2]
        if len(kind) == 2 and kind not in (b'\x00\x00', b'\x00\x01'):  # plain CDR, BE, LE
            with pytest.raises(forecast_cdr.UnsupportedEncapsulation):
                decode(damaged)
            outcomes['refused by name'] += 1
            continue
        prefix = 'big-endian ' if kind == b'\x00\x00' else ''
        theirs, garbled = rclpy_reads(damaged, message_class)
        try:
            ours = decode(damaged)
        except CdrError as error:
            if theirs is not None and garbled:
                outcomes[prefix + 'rclpy reads a sequence past the end'] += 1  # refused here
                continue
            assert theirs is None, f'rclpy reads what we refuse ({error}): {damaged!r}'
            outcomes[prefix + 'both refuse'] += 1
            continue
        assert theirs is not None, f'we read what rclpy refuses: {damaged!r}'
        assert same(ours, theirs), damaged
        outcomes[prefix + 'both read'] += 1


def test_the_cdr_reader_agrees_with_rclpy_on_damaged_bytes():
    rng = np.random.default_rng(11)
    outcomes = Counter()
    for _ in range(40):
        msg = random_message(rng, max_agents=4)
        for data in (serialize_message(msg), write_cdr(msg, big_endian=True)):
            compare_with_rclpy(mutations(data, rng, 25), ForecastArray, decode_forecast_array,
                               same_message, outcomes)
    for prefix in ('', 'big-endian '):
        assert outcomes[prefix + 'both read'] > 200, outcomes
        assert outcomes[prefix + 'both refuse'] > 200, outcomes
    assert outcomes['big-endian rclpy reads a sequence past the end'] > 0, outcomes


def test_the_node_publishes_no_big_endian_message_that_rclpy_reads_garbled(ros_context):
    # rclpy warns of a count past the end, then reads on: the node used to publish that.
    node = CapturedNode(ros_context)
    rng = np.random.default_rng(12)
    garbled = 0
    try:
        for _ in range(30):
            for damaged in mutations(write_cdr(random_message(rng, max_agents=4), True), rng,
                                     20):
                theirs, warned = rclpy_reads(damaged, ForecastArray)
                if theirs is None or not warned:
                    continue
                garbled += 1
                before = len(node.published)
                node.node.process_serialized(damaged)
                assert len(node.published) == before, damaged
        assert garbled > 5
        assert node.node.message_counts()['malformed'] == garbled
    finally:
        node.node.destroy_node()


@pytest.fixture(scope='module')
def small_log(tmp_path_factory):
    path = str(tmp_path_factory.mktemp('logs') / 'small.mcap')
    write_simulated_log(path, SimulationConfig(seed=1, duration_s=6.0))
    return path


LOG_COMMANDS = {
    'evaluate': ['--bootstrap', '5'],
    'wta-report': [],
    'fit-em': ['--epochs', '1', '--temperatures', '1', '--out', '{tmp}/head'],
    'replay': ['--rate', '100'],
}


def test_damaged_logs_give_one_line_through_every_command(small_log, tmp_path, ros_domain):
    data = open(small_log, 'rb').read()
    rng = np.random.default_rng(5)
    codes = {command: {0: 0, 2: 0} for command in LOG_COMMANDS}
    for index in range(30):
        damaged = bytearray(data)
        if index % 3 == 0:
            for _ in range(rng.integers(1, 8)):
                damaged[rng.integers(0, len(damaged))] = rng.integers(0, 256)
        elif index % 3 == 1:
            start = int(rng.integers(0, len(damaged) - 64))
            damaged[start:start + 64] = bytes(rng.integers(0, 256, 64, dtype=np.uint8))
        else:
            damaged = damaged[:rng.integers(0, len(damaged))]
        path = tmp_path / f'damaged_{index}.mcap'
        path.write_bytes(bytes(damaged))
        for command, options in LOG_COMMANDS.items():
            errors = io.StringIO()
            with contextlib.redirect_stderr(errors), contextlib.redirect_stdout(io.StringIO()):
                code = main([command, str(path)] + [o.format(tmp=tmp_path) for o in options])
            text = errors.getvalue()
            assert code in (0, 2), (command, index, text)
            assert 'Traceback' not in text, (command, index, text)
            if code == 2:
                assert [line for line in text.splitlines() if 'error:' in line] == [
                    line for line in text.splitlines() if line.startswith(
                        f'wta_pruner {command}: error: ')] != [], (command, index, text)
            codes[command][code] += 1
    for command, counts in codes.items():
        assert counts[2] >= 10, (command, counts)  # most damage is found and named
