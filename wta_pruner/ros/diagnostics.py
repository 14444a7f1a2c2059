"""
What the node reports on /diagnostics: its counters, and one status built from them.

:class:`PruningStats` counts since start (and since the last report, for the level);
:func:`pruning_status` makes the DiagnosticStatus of one report:

- ERROR after ``error_reports`` reports in a row in which input came and nothing was
  published (every message dropped: malformed, failed); WARN from the first such
  report, naming the reason counted most often; back to OK with the first output.
  A report without input keeps the count (no output has come since) and adds none.
- WARN while anything else went wrong since the last one (agents rejected, messages
  refused by name (an unsupported encapsulation), late or lost before the node,
  survived errors, agents the EM head failed on, publishers with QoS the input cannot
  match, a head used outside what it was validated for).
- OK otherwise; with no input since the last report the message says the node is
  waiting for input. A managed node that is not active is OK and says so
  (``lifecycle_state``): inactive by request is not broken.
"""

from collections import Counter, deque

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.validation import MESSAGE_REASONS, REJECTION_REASONS

PERCENTILE_WINDOW = 1000  # messages behind the processing-time percentiles
UNMANAGED = 'unmanaged'  # lifecycle_state of the plain node, which is always taking input
# Why a received message gave no output (what PruningStats.drop is given), as reported.
DROP_TEXT = {'malformed': 'malformed (not the input type)',
             'frame_id_too_long': 'header.frame_id too long',
             'failed': 'failed (an unexpected error)'}


class PruningStats:
    """Counters and processing times since start, and since the last report."""

    def __init__(self) -> None:
        self.received = 0
        self.received_since_report = 0
        self.published_since_report = 0
        self.dropped_since_report = Counter()  # reason -> received messages without output
        self.dropped_unanswered = Counter()  # the same, since the last output
        self.last_drop = {}  # reason -> the last one's one-line detail
        self.silent_reports = 0  # reports in a row with input and no output
        self.skipped = 0  # never taken: lost before the node (publisher sequence gaps)
        self.skipped_since_report = 0
        self.malformed = 0
        self.refused = Counter()  # whole messages, by reason (MESSAGE_REASONS)
        self.refused_since_report = 0
        self.published = 0
        self.agents_in = 0
        self.agents_out = 0
        self.rejected = Counter()
        self.rejected_since_report = 0
        self.rescored = 0
        self.not_rescored = 0
        self.rescore_failed = 0
        self.rescore_failed_since_report = 0  # agents the head failed on: WARN
        self.below_floor = 0  # kept modes dropped by min_probability
        self.truncated = 0  # PredictedObjects cut to the type's bounds
        self.failed = 0  # messages an unexpected error kept from being answered
        self.qos_incompatible = 0  # input publishers found with QoS that cannot match
        self.qos_incompatible_since_report = 0
        self.exceptions = Counter()  # by type name, survived anywhere in the node
        self.exceptions_since_report = 0
        self.times_ms = []
        self.recent_ms = deque(maxlen=PERCENTILE_WINDOW)
        self.last_ms = float('nan')
        self.applied = Counter()
        self.fallbacks = 0
        self.merges_stopped = 0
        self.overruns = 0
        self.overruns_since_report = 0

    def take(self) -> None:
        """Count one input message taken."""
        self.received += 1
        self.received_since_report += 1

    def drop(self, reason: str, detail: str) -> None:
        """Count a taken message that gives no output: ``reason`` (a DROP_TEXT key), why."""
        self.dropped_since_report[reason] += 1
        self.dropped_unanswered[reason] += 1
        self.last_drop[reason] = detail

    def restart(self) -> None:
        """Forget the reports without output (a managed node activated again)."""
        self.silent_reports = 0
        self.dropped_unanswered.clear()

    def record(self, result, elapsed_ms: float, budget_ms: float = 0.0) -> None:
        """Count one processed message; ``budget_ms`` > 0 counts it late past that."""
        self.published += 1
        self.published_since_report += 1
        self.dropped_unanswered.clear()
        self.applied.update(outcome.method for outcome in result.outcomes)
        self.fallbacks += result.fallback
        self.merges_stopped += result.stopped
        late = budget_ms > 0 and elapsed_ms > budget_ms
        self.overruns += late
        self.overruns_since_report += late
        self.recent_ms.append(elapsed_ms)
        self.agents_in += result.agents_in
        self.agents_out += result.agents_out
        self.rejected.update(reason for _, reason in result.rejections)
        self.rejected_since_report += len(result.rejections)
        self.rescored += result.rescored
        self.not_rescored += result.not_rescored
        self.rescore_failed += result.rescore_failed
        self.rescore_failed_since_report += result.rescore_failed
        self.below_floor += result.modes_below_floor
        self.times_ms.append(elapsed_ms)
        self.last_ms = elapsed_ms

    def refuse(self, reason: str) -> None:
        """Count one message refused as a whole, by its reason (``MESSAGE_REASONS``)."""
        self.refused[reason] += 1
        self.refused_since_report += 1

    def report_values(self) -> list:
        """Return key-value pairs for diagnostics and clear the per-report window."""
        window = np.array(self.times_ms)
        recent = np.array(self.recent_ms)

        def summary(reduce):
            return f'{reduce(window):.3f}' if window.size else 'n/a'

        def percentile(q):
            return f'{np.percentile(recent, q):.3f}' if recent.size else 'n/a'
        values = {
            'messages_received': self.received,
            'messages_skipped': self.skipped,
            'messages_malformed': self.malformed,
            **{f'messages_{reason}': self.refused.get(reason, 0) for reason in MESSAGE_REASONS},
            'messages_published': self.published,
            'messages_failed': self.failed,
            'agents_received': self.agents_in,
            'agents_published': self.agents_out,
            'agents_rejected': sum(self.rejected.values()),
            'agents_rescored': self.rescored,
            'agents_not_rescored_head_mismatch': self.not_rescored,
            'agents_not_rescored_head_failed': self.rescore_failed,
            'modes_below_probability_floor': self.below_floor,
            'outputs_cut_to_type_bounds': self.truncated,
            'input_qos_incompatible': self.qos_incompatible,
            'exceptions': sum(self.exceptions.values()),
            'reports_without_output': self.silent_reports,
            'processing_time_ms_last': f'{self.last_ms:.3f}',
            'processing_time_ms_mean': summary(np.mean),
            'processing_time_ms_max': summary(np.max),
            'processing_window_messages': len(self.times_ms),
            'processing_time_ms_p50': percentile(50),
            'processing_time_ms_p90': percentile(90),
            'processing_time_ms_p99': percentile(99),
            'processing_time_ms_recent_max': percentile(100),
            'processing_recent_messages': len(self.recent_ms),
            'budget_fallbacks': self.fallbacks,
            'budget_merges_stopped': self.merges_stopped,
            'budget_overruns': self.overruns,
        }
        for method in registry.names():
            values[f'applied_{method}'] = self.applied.get(method, 0)
        for reason in REJECTION_REASONS:
            values[f'rejected_{reason}'] = self.rejected.get(reason, 0)
        for name, count in sorted(self.exceptions.items()):
            values[f'exceptions_{name}'] = count
        self.times_ms = []
        return [KeyValue(key=key, value=str(value)) for key, value in values.items()]

    def problems(self, incompatible_publishers: int = 0) -> list:
        """Describe what went wrong since the last report (empty: nothing)."""
        found = []
        # Without any output the run of reports without output says it (no_output).
        dropped = (self.dropped_since_report['malformed']
                   + self.dropped_since_report['frame_id_too_long']
                   if self.published_since_report else 0)
        for count, text in (
                (dropped, 'input messages dropped (malformed or frame_id too long)'),
                (self.exceptions_since_report, 'errors survived'),
                (self.rescore_failed_since_report, 'agents not rescored (the EM head failed)'),
                (incompatible_publishers, 'input publishers with incompatible QoS'),
                (self.rejected_since_report, 'agents rejected'),
                (self.refused_since_report, 'messages in an unsupported encapsulation'),
                (self.overruns_since_report, 'messages over the latency budget'),
                (self.skipped_since_report, 'input messages skipped')):
            if count:
                found.append(f'{count} {text}')
        return found

    def no_output(self) -> str:
        """
        Count this report in a run without output; return what it says, or '' (output).

        A report whose input all gave no output adds one; one with an output ends the
        run; one without input keeps it. The reason named is the one counted most often
        since the last report (without input: since the last output).
        """
        if self.published_since_report:
            self.silent_reports = 0
        elif self.dropped_since_report:
            self.silent_reports += 1
        if not self.silent_reports:
            return ''
        counts = self.dropped_since_report or self.dropped_unanswered
        if not counts:  # a managed node activated again, nothing taken since
            return ''
        reason, count = counts.most_common(1)[0]
        detail = self.last_drop.get(reason, '')
        head = (f'no output from {self.received_since_report} input messages since last '
                'report' if self.received_since_report else
                'no input since last report and no output since the input before')
        return (f'{head} ({self.silent_reports} report(s) in a row); the most counted '
                f'reason: {DROP_TEXT.get(reason, reason)}, {count} message(s)'
                + (f', the last: {detail}' if detail else ''))

    def start_report(self) -> None:
        """Clear the counts since the last report."""
        self.received_since_report = self.published_since_report = 0
        self.dropped_since_report.clear()
        self.rejected_since_report = self.overruns_since_report = 0
        self.refused_since_report = 0
        self.skipped_since_report = self.exceptions_since_report = 0
        self.rescore_failed_since_report = self.qos_incompatible_since_report = 0


def pruning_status(name: str, hardware_id: str, stats: PruningStats, idle_text: str,
                   unmatched_publishers: int = 0, head_mismatch: str = '',
                   extra_values=(), error_reports: int = 10,
                   lifecycle_state: str = UNMANAGED) -> DiagnosticStatus:
    """
    Build one report's status and clear the per-report counts of ``stats``.

    ``unmatched_publishers``: publishers of the input topic left unmatched after an
    incompatible-QoS event (WARN for as long as one is left); ``head_mismatch``: how the
    EM head runs outside what it was validated for; ``extra_values``: more KeyValues;
    ``error_reports``: reports in a row with input and no output that make an ERROR;
    ``lifecycle_state``: a managed node's state label (OK unless 'active').
    """
    incompatible = stats.qos_incompatible_since_report or unmatched_publishers
    problems = stats.problems(incompatible)
    silent = stats.no_output()
    status = DiagnosticStatus(name=name, hardware_id=hardware_id)
    if lifecycle_state not in (UNMANAGED, 'active'):
        status.level = DiagnosticStatus.OK  # not taking input, by request
        status.message = f'{lifecycle_state}: not taking input ({idle_text})'
    else:
        status.level = DiagnosticStatus.WARN if problems or head_mismatch or silent \
            else DiagnosticStatus.OK
        if silent and stats.silent_reports >= error_reports:
            status.level = DiagnosticStatus.ERROR
        if not stats.received_since_report:
            idle_text = f'waiting for input ({idle_text})'
        status.message = '; '.join(
            ([silent] if silent else [])
            + ([', '.join(problems) + ' since last report'] if problems else [])) or idle_text
        if head_mismatch:
            status.message += f'; EM head not validated for this selection: {head_mismatch}'
    stats.start_report()
    status.values = (stats.report_values() + [KeyValue(key='lifecycle_state',
                                                       value=lifecycle_state)]
                     + list(extra_values))
    return status
