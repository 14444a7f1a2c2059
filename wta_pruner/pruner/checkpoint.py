"""
The one checkpoint format: a folder of a JSON config and float32 arrays, bound by a hash.

``<config_file>`` holds ``{"config": {...}, "weights_sha256": "...", ...}`` and
``weights.npz`` the named arrays, numpy's own format (a zip of ``.npy`` files, stored
uncompressed). Loading needs numpy only and runs no code from the folder: both files
are read in bounded chunks (regular files only; the weights' bound follows from the
shapes the config implies), the hash is checked, every array's name, shape and dtype
are checked against what the caller expects before its data is read (float32, the
dtype inference uses: nothing is converted, so nothing overflows or loses its imaginary
part on the way), numpy reads the arrays with ``allow_pickle=False``, and every value
must be finite. The caller builds and checks its config from the record first. Used by
the EM head (the node) and the reference forecaster (the workbench). Why npz and not
safetensors or torch's pickles: docs/em-head-format.md. A folder of the old format
(``weights.pt``) is refused with the command that converts it.
"""

import hashlib
import io
import json
import math
import os
import stat
from typing import Callable, Dict, Optional, Type
import zipfile

import numpy as np
from numpy.lib import format as npy_format

from wta_pruner.pruner.errors import one_line

WEIGHTS_FILE = 'weights.npz'
TORCH_WEIGHTS_FILE = 'weights.pt'  # the format before this one: a torch pickle
CONVERT_COMMAND = 'wta_pruner convert-head'
DTYPE = np.dtype(np.float32)  # what inference computes in; nothing else is read
MAX_CONFIG_BYTES = 1 << 20
MAX_WEIGHTS_BYTES = 64 << 20
# Room for one array's .npy header and its zip entries (local and central, zip64).
_ARRAY_OVERHEAD_BYTES = 4096
# A fixed time in every zip entry, so that the same arrays give the same bytes (and hash).
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class CheckpointError(ValueError):
    """A checkpoint folder that is missing, corrupt, tampered with, too big or unsafe."""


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


def encode_arrays(arrays: Dict[str, np.ndarray]) -> bytes:
    """
    Return ``arrays`` as the bytes of an npz file: stored, in the given order, no time.

    The same arrays always give the same bytes. ValueError for an array that is not
    float32 or not finite (nothing is saved that could not be loaded).
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, 'w', zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, array in arrays.items():
            array = np.asarray(array)
            if array.dtype != DTYPE or not np.isfinite(array).all():
                raise ValueError(f'{name}: only finite float32 arrays are saved, got '
                                 f'{array.dtype}')
            entry = io.BytesIO()
            npy_format.write_array(entry, np.ascontiguousarray(array), allow_pickle=False)
            archive.writestr(zipfile.ZipInfo(name + '.npy', date_time=_ZIP_TIME),
                             entry.getvalue())
    return buffer.getvalue()


def weights_limit(shapes: Dict[str, tuple]) -> int:
    """Return the most bytes an npz file of float32 arrays of these shapes may take."""
    data = sum(math.prod(shape) for shape in shapes.values()) * DTYPE.itemsize
    return data + _ARRAY_OVERHEAD_BYTES * (len(shapes) + 1)


def decode_arrays(data: bytes, shapes: Dict[str, tuple], source: str,
                  error: Type[Exception] = CheckpointError) -> Dict[str, np.ndarray]:
    """
    Read the npz ``data``: exactly the arrays ``shapes`` names, float32, finite.

    Names, shapes and dtypes are read from the headers and checked before any array's
    data; then numpy reads each with ``allow_pickle=False``. ``error`` (one line, naming
    ``source``) for anything else: another archive, an array missing or extra, another
    dtype (float64, float16, complex, objects), another shape, NaN or infinity.
    """
    # Only a zip goes to numpy: it would read a lone .npy (allocating what its header
    # claims) and try anything else as a pickle (refused, but not to be tried).
    if not data.startswith((b'PK\x03\x04', b'PK\x05\x06')):
        raise error(f'{source}: not an npz archive')
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as failure:  # a damaged zip
        raise error(f'{source}: not an npz archive ({one_line(failure)})') from None
    with archive:
        found = sorted(archive.files)
        if found != sorted(shapes):
            raise error(f'{source}: holds {", ".join(found) or "nothing"}; expected '
                        f'{", ".join(sorted(shapes))}')
        try:
            for name, shape in shapes.items():
                with archive.zip.open(name + '.npy') as member:
                    version = npy_format.read_magic(member)
                    read_header = {(1, 0): npy_format.read_array_header_1_0,
                                   (2, 0): npy_format.read_array_header_2_0}.get(version)
                    if read_header is None:
                        raise ValueError(f'{name}: .npy format version {version}')
                    found_shape, _, dtype = read_header(member)
                if dtype != DTYPE:
                    raise error(f'{source}: {name} is {dtype}, not float32 (the dtype '
                                'inference uses; nothing is converted on load)')
                if tuple(found_shape) != tuple(shape):
                    raise error(f'{source}: {name} has shape {tuple(found_shape)}, its '
                                f'config needs {tuple(shape)}')
            arrays = {name: archive[name] for name in shapes}
        except error:
            raise
        except Exception as failure:  # a damaged entry: zip, header or data
            raise error(f'{source}: refused to load ({one_line(failure)})') from None
    for name, array in arrays.items():
        if array.dtype != DTYPE or array.shape != tuple(shapes[name]):
            raise error(f'{source}: {name} read as {array.dtype} {array.shape}')
        if not np.isfinite(array).all():
            raise error(f'{source}: {name} has NaN or infinite values')
    return arrays


def json_ready(value):
    """Replace non-finite floats by None, recursively, for JSON."""
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def save_checkpoint(folder: str, config_file: str, config: dict,
                    arrays: Dict[str, np.ndarray], extra: Optional[dict] = None) -> None:
    """Write ``weights.npz`` and ``config_file`` (the config, the weights' hash, ``extra``)."""
    data = encode_arrays(arrays)
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, WEIGHTS_FILE), 'wb') as stream:
        stream.write(data)
    record = {'config': config, 'weights_sha256': hashlib.sha256(data).hexdigest()}
    record.update(extra or {})
    with open(os.path.join(folder, config_file), 'w', encoding='utf-8') as stream:
        # Plain JSON: an infinite bound (too few tracks to bound anything) is null.
        json.dump(json_ready(record), stream, indent=2, allow_nan=False)


def read_record(folder: str, config_file: str, what: str,
                error: Type[Exception] = CheckpointError) -> dict:
    """
    Read the config file of a checkpoint folder: the record {config, weights_sha256, ...}.

    ``error`` (one line) for a folder that is not ``what`` (no config file, no weights
    file), one of the old format (naming the command that converts it), or a corrupt
    config file.
    """
    config_path = os.path.join(folder, config_file)
    weights = os.path.join(folder, WEIGHTS_FILE)
    if (not os.path.lexists(weights) and os.path.lexists(config_path)
            and os.path.lexists(os.path.join(folder, TORCH_WEIGHTS_FILE))):
        raise error(f'{folder}: {TORCH_WEIGHTS_FILE} is the old torch format, which this '
                    f'build does not read; convert it: {CONVERT_COMMAND} {folder} --out '
                    'NEW_FOLDER')
    for required in (config_path, weights):
        if not os.path.lexists(required):
            raise error(f'{folder}: not {what} (missing {os.path.basename(required)})')
    return read_config_file(config_path, error)


def read_config_file(config_path: str, error: Type[Exception] = CheckpointError) -> dict:
    """Read a checkpoint's config file (bounded, regular files only); ``error`` if corrupt."""
    try:
        record = json.loads(read_bounded(config_path, MAX_CONFIG_BYTES, error=error)
                            .decode('utf-8'))
        if not isinstance(record, dict) or not isinstance(record.get('config'), dict):
            raise ValueError('no config mapping')
    except error:
        raise
    except (ValueError, RecursionError) as failure:
        raise error(f'{config_path}: corrupt config ({one_line(failure)})') from None
    return record


def load_checkpoint(folder: str, config_file: str, what: str,
                    make_config: Callable[[dict], object],
                    array_shapes: Callable[[object], Dict[str, tuple]],
                    error: Type[Exception] = CheckpointError) -> tuple:
    """
    Read and check a checkpoint folder; return (config, {name: float32 array}).

    ``make_config(record)`` builds and checks the config (raising ``error``) before the
    weights are read; ``array_shapes(config)`` says which arrays, of which shapes, the
    weights must hold (and so how many bytes they may take). ``what`` names the kind in
    the error for a folder that is not one ('an EM head'). Every failure is an
    ``error`` with one line.
    """
    record = read_record(folder, config_file, what, error)
    config = make_config(record)
    shapes = array_shapes(config)
    weights = os.path.join(folder, WEIGHTS_FILE)
    limit = weights_limit(shapes)
    if limit > MAX_WEIGHTS_BYTES:
        raise error(f'{os.path.join(folder, config_file)}: its weights would take {limit} '
                    f'bytes, more than the {MAX_WEIGHTS_BYTES} a checkpoint may have')
    data = read_bounded(weights, limit, error=error)
    if hashlib.sha256(data).hexdigest() != record.get('weights_sha256'):
        raise error(f'{weights}: contents do not match the hash in {config_file} '
                    '(modified or from another checkpoint)')
    return config, decode_arrays(data, shapes, weights, error)
