"""
The one checkpoint format: a folder of a JSON config and tensors, bound by a hash.

``<config_file>`` holds ``{"config": {...}, "weights_sha256": "...", ...}`` and
``weights.pt`` a torch state dict of tensors only. Loading reads both files in bounded
chunks (regular files only), checks the hash, unpickles nothing but tensors
(``weights_only``) and refuses non-finite weights; the caller builds and checks its
config from the record (before the weights are read). Used by the EM head and the
reference forecaster.
"""

import hashlib
import io
import json
import os
import stat
from typing import Callable, Optional, Type

import torch

WEIGHTS_FILE = 'weights.pt'
MAX_CONFIG_BYTES = 1 << 20
MAX_WEIGHTS_BYTES = 64 << 20


class CheckpointError(ValueError):
    """A checkpoint folder that is missing, corrupt, tampered with, too big or unsafe."""


def one_line(error: BaseException) -> str:
    """Describe ``error`` in one line: its type and the first line of its text."""
    text = str(error).strip().splitlines()
    return f'{type(error).__name__}{": " + text[0] if text else ""}'


def read_bounded(path: str, max_bytes: int, chunk_bytes: int = 1 << 20,
                 error: Type[Exception] = CheckpointError) -> bytes:
    """
    Read a regular file of at most ``max_bytes``, in chunks; ``error`` with why not.

    A link to a device, a FIFO or a folder is refused before anything is read, and a
    file that grows past the limit while it is read is refused too.
    """
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer (it is refused below).
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as failure:
        raise error(f'{path}: cannot open ({failure.strerror or failure})') from None
    try:
        status = os.fstat(descriptor)
        if not stat.S_ISREG(status.st_mode):
            raise error(f'{path}: not a regular file')
        if status.st_size > max_bytes:
            raise error(f'{path}: {status.st_size} bytes, more than the {max_bytes} a '
                        'checkpoint file may have')
        chunks, size = [], 0
        while size <= max_bytes:
            chunk = os.read(descriptor, chunk_bytes)
            if not chunk:
                return b''.join(chunks)
            chunks.append(chunk)
            size += len(chunk)
    except OSError as failure:
        raise error(f'{path}: cannot read ({failure.strerror or failure})') from None
    finally:
        os.close(descriptor)
    raise error(f'{path}: more than the {max_bytes} bytes a checkpoint file may have')


def save_checkpoint(folder: str, config_file: str, config: dict, state_dict: dict,
                    extra: Optional[dict] = None) -> None:
    """Write ``weights.pt`` and ``config_file`` (the config, the weights' hash, ``extra``)."""
    os.makedirs(folder, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(state_dict, buffer)
    data = buffer.getvalue()
    with open(os.path.join(folder, WEIGHTS_FILE), 'wb') as stream:
        stream.write(data)
    record = {'config': config, 'weights_sha256': hashlib.sha256(data).hexdigest()}
    record.update(extra or {})
    with open(os.path.join(folder, config_file), 'w', encoding='utf-8') as stream:
        json.dump(record, stream, indent=2)


def load_checkpoint(folder: str, config_file: str, what: str,
                    make_config: Callable[[dict], object],
                    error: Type[Exception] = CheckpointError) -> tuple:
    """
    Read and check a checkpoint folder; return (config, state dict).

    ``make_config(record)`` builds and checks the config (raising ``error``) before the
    weights are read. ``what`` names the kind in the error for a folder that is not one
    ('an EM head'). Every failure is an ``error`` with one line.
    """
    config_path = os.path.join(folder, config_file)
    weights = os.path.join(folder, WEIGHTS_FILE)
    for required in (config_path, weights):
        if not os.path.lexists(required):
            raise error(f'{folder}: not {what} (missing {os.path.basename(required)})')
    try:
        record = json.loads(read_bounded(config_path, MAX_CONFIG_BYTES, error=error)
                            .decode('utf-8'))
        if not isinstance(record, dict) or not isinstance(record.get('config'), dict):
            raise ValueError('no config mapping')
    except error:
        raise
    except (ValueError, RecursionError) as failure:
        raise error(f'{config_path}: corrupt config ({one_line(failure)})') from None
    config = make_config(record)
    data = read_bounded(weights, MAX_WEIGHTS_BYTES, error=error)
    if hashlib.sha256(data).hexdigest() != record.get('weights_sha256'):
        raise error(f'{weights}: contents do not match the hash in {config_file} '
                    '(modified or from another checkpoint)')
    try:
        state = torch.load(io.BytesIO(data), map_location='cpu', weights_only=True)
    except Exception as failure:  # weights_only refuses pickled code: UnpicklingError
        raise error(f'{weights}: refused to load ({one_line(failure)})') from None
    if not isinstance(state, dict) or not all(isinstance(t, torch.Tensor)
                                              for t in state.values()):
        raise error(f'{weights}: not a state dict of tensors')
    for name, tensor in state.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise error(f'{weights}: {name} has NaN or infinite values')
    return config, state
