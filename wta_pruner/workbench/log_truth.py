"""
Forecasts of logs with their ground truth: the one log-evaluation reader.

Every tool that scores logs (demo, wta-report, fit-em, evaluate) reads them here:
:func:`batches_with_truth` / :func:`logs_with_truth`, logs in, batches of arrays with
their ground truth out (:class:`~wta_pruner.workbench.evaluation.TruthBatch`). The
forecasts are read as the node reads them (:mod:`wta_pruner.tooling.log_data`), and the
ground truth follows from the log alone, from its ``AgentStateArray`` track topic.
"""

from collections import Counter
from typing import Iterator, Optional

import numpy as np

from wta_pruner.tooling.log_data import forecast_arrays, forecast_batches, load_tracks
from wta_pruner.tooling.mcap_log import LogReader
from wta_pruner.tooling.tracks import TrackHistory
from wta_pruner.workbench.evaluation import TruthBatch, usable_truth


def batches_with_truth(reader: LogReader, tracks: Optional[TrackHistory] = None,
                       topic: Optional[str] = None, counts: Optional[dict] = None,
                       group: str = '') -> Iterator[TruthBatch]:
    """
    Yield the log's forecasts that have ground truth, batch by batch, as arrays.

    The one log-evaluation reader: ForecastArrays of the log's forecast topic (or
    ``topic``) are split by :func:`forecast_batches` (agents the node would reject left
    out), and the ground truth comes from ``tracks``, by default the log's own track
    topic. Agents without a valid future step are left out, and so are agents whose
    truth is not finite where the track was observed. ``counts`` (a dict) gets
    ``messages``, ``forecasts`` (agents with valid values), ``skipped_no_truth``,
    ``skipped_invalid_truth``, ``skipped_invalid`` (what the node would reject) with
    ``skipped_reasons`` ({reason: count}) and ``skipped_chunks`` (log chunks too large
    to read) added; track ids are ``f'{group}:{agent_id}'``.
    """
    chunks_before = reader.skipped_chunks
    tracks = load_tracks(reader) if tracks is None else tracks
    counts = {} if counts is None else counts
    for key in ('messages', 'forecasts', 'skipped_no_truth', 'skipped_invalid_truth',
                'skipped_invalid', 'skipped_chunks'):
        counts.setdefault(key, 0)
    reasons = Counter(counts.get('skipped_reasons', {}))
    for msg in forecast_arrays(reader, topic):
        counts['messages'] += 1
        invalid = Counter()
        batches = forecast_batches(msg, invalid)
        counts['skipped_invalid'] += sum(invalid.values())
        reasons.update(invalid)
        counts['skipped_reasons'] = dict(reasons)
        for batch in batches:
            truth, valid = tracks.futures(batch.agent_ids, batch.stamp_ns, batch.step_ns,
                                          batch.positions.shape[2])
            has_truth = valid.any(axis=1)
            keep = usable_truth(truth, valid)
            counts['forecasts'] += keep.size
            counts['skipped_no_truth'] += int((~has_truth).sum())
            counts['skipped_invalid_truth'] += int((has_truth & ~keep).sum())
            if not keep.any():
                continue
            ids = [agent_id for agent_id, kept in zip(batch.agent_ids, keep) if kept]
            yield TruthBatch(
                stamp_ns=batch.stamp_ns, step_ns=batch.step_ns, agent_ids=ids,
                groups=np.array([f'{group}:{agent_id}' for agent_id in ids]),
                positions=batch.positions[keep], probabilities=batch.probabilities[keep],
                covariances=None if batch.covariances is None else batch.covariances[keep],
                current=batch.current[keep], headings=batch.headings[keep],
                truth=truth[keep], valid=valid[keep], tracks=tracks,
                agent_types=None if batch.agent_types is None else batch.agent_types[keep])
    counts['skipped_reasons'] = dict(reasons)
    counts['skipped_chunks'] += reader.skipped_chunks - chunks_before


def logs_with_truth(paths, topic: Optional[str] = None, counts: Optional[dict] = None,
                    prefix: str = '') -> Iterator[TruthBatch]:
    """:func:`batches_with_truth` of each log in turn; track ids ``f'{prefix}{index}:id'``."""
    for index, path in enumerate(paths):
        yield from batches_with_truth(LogReader(path), topic=topic, counts=counts,
                                      group=f'{prefix}{index}')
