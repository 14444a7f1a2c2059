"""
Play MCAP logs onto ROS topics at recorded timing, and record topics into MCAP logs.

Both move CDR bytes without decoding them: the player publishes serialized messages,
the recorder subscribes in raw mode, as rosbag2 does. The player waits in slices of
at most :data:`STOP_POLL_S`, so a signal that shuts the ROS context down (rclpy's
handlers do, for SIGINT and SIGTERM) stops it that soon, and it plays a gap in log time
longer than ``max_gap_s`` as ``max_gap_s``: a log whose times jump ahead does not hold
it for as long as the jump.
"""

from dataclasses import dataclass, field
import math
import time
from typing import Callable, Dict, Iterable, Optional

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from wta_pruner.ros.interfaces import forecast_qos
from wta_pruner.tooling import schemas
from wta_pruner.tooling.mcap_log import (LogError, LogReader, LogWriter, MAX_CHUNK_BYTES,
                                         qos_profiles_yaml)


DEFAULT_MAX_GAP_S = 5.0  # log time between two messages played at most as this (at rate 1)
STOP_POLL_S = 0.05  # the longest the player sleeps before it checks whether to stop


def poll_until(predicate, timeout_s: float, period_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


@dataclass
class PlaybackReport:
    """What a playback sent."""

    sent: Dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    max_lateness_ms: float = 0.0
    gaps_cut: int = 0  # gaps in log time played shorter, as max_gap_s
    log_time_cut_s: float = 0.0  # log time those cuts left out
    stopped: bool = False  # stopped before the end of the log
    skipped_chunks: int = 0  # log chunks too large to decompress (mcap_log.MAX_CHUNK_BYTES)

    def lines(self) -> list:
        """Human-readable summary, one line per topic."""
        rows = [f'{count:8d}  {topic}' for topic, count in sorted(self.sent.items())]
        rows.append(f'sent {sum(self.sent.values())} messages in {self.duration_s:.2f} s '
                    f'(at most {self.max_lateness_ms:.1f} ms behind schedule)')
        if self.gaps_cut:
            rows.append(f'cut {self.gaps_cut} gaps in log time, {self.log_time_cut_s:.3f} s '
                        'of log time left out')
        if self.skipped_chunks:
            rows.append(f'skipped {self.skipped_chunks} log chunks larger than '
                        f'{MAX_CHUNK_BYTES >> 20} MiB decompressed')
        if self.stopped:
            rows.append('stopped before the end of the log')
        return rows


class LogPlayer:
    """
    Publishes a log's messages at their recorded log times, scaled by ``rate``.

    A gap in log time between two messages longer than ``max_gap_s`` is played as
    ``max_gap_s`` (then scaled by ``rate``); ``math.inf`` plays every gap as it is.
    """

    def __init__(self, node: Node, reader: LogReader, topics: Optional[Iterable[str]] = None,
                 remap: Optional[Dict[str, str]] = None, rate: float = 1.0,
                 depth: int = 10, max_gap_s: float = DEFAULT_MAX_GAP_S) -> None:
        if not rate > 0 or not math.isfinite(rate):
            raise ValueError(f'rate must be > 0 and finite, got {rate}')
        if not max_gap_s >= 0:
            raise ValueError(f'max_gap_s must be >= 0, got {max_gap_s}')
        self._max_gap_ns = max_gap_s * 1e9
        self._node = node
        self._reader = reader
        self._topics = None if topics is None else list(topics)
        self._remap = dict(remap or {})
        self._rate = rate
        available = reader.topics
        selected = self._topics if self._topics is not None else list(available)
        missing = [topic for topic in selected if topic not in available]
        if missing:
            raise LogError(f'{reader.path}: no topic {", ".join(missing)} in the log '
                           f'(has {", ".join(sorted(available)) or "none"})')
        self._publishers = {
            topic: node.create_publisher(schemas.message_class(available[topic]),
                                         self._remap.get(topic, topic), forecast_qos(depth))
            for topic in selected
        }

    @property
    def output_topics(self) -> list:
        """Return the topics this player publishes on, after remapping."""
        return [publisher.topic_name for publisher in self._publishers.values()]

    def _stopping(self) -> bool:
        return not self._node.context.ok()

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait until every publisher has a matched subscriber; False on timeout or stop."""
        return poll_until(lambda: self._stopping() or all(
            p.get_subscription_count() > 0 for p in self._publishers.values()),
            timeout_s) and not self._stopping()

    def play(self, should_stop: Optional[Callable[[], bool]] = None) -> PlaybackReport:
        """
        Publish every selected message; returns what was sent.

        Stops early, within :data:`STOP_POLL_S` of a wait, when ``should_stop()`` is
        true (by default: when the node's context has been shut down, as rclpy's
        SIGINT and SIGTERM handlers do); the report says so.
        """
        should_stop = should_stop or self._stopping
        report = PlaybackReport(sent={self._publishers[t].topic_name: 0
                                      for t in self._publishers})
        started = time.monotonic()
        previous_log_time = None
        schedule_ns = 0.0  # log time since the first message, gaps cut
        for message in self._reader.messages(self._publishers):
            if previous_log_time is not None:
                gap_ns = message.log_time_ns - previous_log_time
                if gap_ns > self._max_gap_ns:
                    report.gaps_cut += 1
                    report.log_time_cut_s += (gap_ns - self._max_gap_ns) * 1e-9
                    gap_ns = self._max_gap_ns
                schedule_ns += max(gap_ns, 0)
            previous_log_time = message.log_time_ns
            due = started + schedule_ns * 1e-9 / self._rate
            wait = due - time.monotonic()
            if wait <= 0:
                report.max_lateness_ms = max(report.max_lateness_ms, -1000.0 * wait)
            while wait > 0 and not should_stop():
                time.sleep(min(wait, STOP_POLL_S))
                wait = due - time.monotonic()
            if should_stop():
                report.stopped = True
                break
            publisher = self._publishers[message.topic]
            publisher.publish(message.data)
            report.sent[publisher.topic_name] += 1
        report.duration_s = time.monotonic() - started
        report.skipped_chunks = self._reader.skipped_chunks
        return report


class TopicRecorder:
    """
    Records topics into a :class:`LogWriter` from raw subscriptions of ``node``.

    A topic's type comes from ``types`` or, failing that, from the ROS graph (the
    recorder waits for a publisher to appear). Spin ``node`` to record.
    """

    def __init__(self, node: Node, writer: LogWriter, topics: Iterable[str],
                 types: Optional[Dict[str, str]] = None, depth: int = 100) -> None:
        self._node = node
        self._writer = writer
        self._depth = depth
        self._types = {topic: schemas.full_type_name(type_name)
                       for topic, type_name in (types or {}).items()}
        self._pending = [node.resolve_topic_name(topic) for topic in topics]
        self._subscriptions = {}
        self.counts = {}
        self._try_subscribe()

    @property
    def missing(self) -> list:
        """Topics whose type is still unknown."""
        return list(self._pending)

    def _try_subscribe(self) -> None:
        graph = dict(self._node.get_topic_names_and_types())
        for topic in list(self._pending):
            type_name = self._types.get(topic)
            if type_name is None and graph.get(topic):
                type_name = graph[topic][0]
            if type_name is None:
                continue
            self._subscribe(topic, type_name)
            self._pending.remove(topic)

    def _subscribe(self, topic: str, type_name: str) -> None:
        message_class = schemas.message_class(type_name)
        self.counts[topic] = 0
        qos_yaml = self._offered_qos(topic)

        def on_message(data, info, topic=topic, type_name=type_name, qos_yaml=qos_yaml):
            self._writer.write_serialized(
                topic, type_name, data, log_time_ns=self._node.get_clock().now().nanoseconds,
                publish_time_ns=info.get('source_timestamp'), qos_yaml=qos_yaml)
            self.counts[topic] += 1

        self._subscriptions[topic] = self._node.create_subscription(
            message_class, topic, on_message, forecast_qos(self._depth), raw=True)

    def _offered_qos(self, topic: str) -> str:
        publishers = self._node.get_publishers_info_by_topic(topic)
        if not publishers:
            return qos_profiles_yaml()
        qos = publishers[0].qos_profile
        return qos_profiles_yaml(
            reliable=qos.reliability == ReliabilityPolicy.RELIABLE, depth=max(int(qos.depth), 0),
            transient_local=qos.durability == DurabilityPolicy.TRANSIENT_LOCAL)

    def close(self) -> None:
        """Stop recording: destroy the subscriptions (the writer stays open)."""
        for subscription in self._subscriptions.values():
            self._node.destroy_subscription(subscription)
        self._subscriptions.clear()

    def wait_for_types(self, timeout_s: float) -> bool:
        """Poll the ROS graph until every topic has a type; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while self._pending and time.monotonic() < deadline:
            time.sleep(0.05)
            self._try_subscribe()
        return not self._pending

    def wait_for_publishers(self, timeout_s: float) -> bool:
        """Wait until every subscription has matched a publisher; False on timeout."""
        return poll_until(lambda: all(s.get_publisher_count() > 0
                                      for s in self._subscriptions.values()), timeout_s)
