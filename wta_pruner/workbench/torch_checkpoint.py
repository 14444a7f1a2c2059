"""
Converting a checkpoint folder of the old torch format (``weights.pt``) to ``weights.npz``.

Before the npz format (:mod:`wta_pruner.pruner.checkpoint`), a folder held its config
and a torch state dict. :func:`convert_checkpoint` reads one as it was checked then
(bounded read, the hash, ``weights_only``: nothing unpickled but tensors), converts
every tensor to float32 (the dtype inference uses) and refuses what does not survive the
conversion (complex or integer tensors, values that overflow float32, NaN), then writes
the new folder beside the old one and loads it back with the loader that will read it.
Torch: a tool, not the node (``wta_pruner convert-head``).
"""

import hashlib
import io
import os
import shutil
import tempfile
import warnings

import numpy as np
import torch

from wta_pruner.pruner import em_head
from wta_pruner.pruner.checkpoint import (CheckpointError, MAX_WEIGHTS_BYTES, read_bounded,
                                          read_config_file, save_checkpoint,
                                          TORCH_WEIGHTS_FILE)
from wta_pruner.pruner.errors import one_line
from wta_pruner.workbench import forecaster

# What a folder can be: its config file, its name, its loader.
KINDS = ((em_head.CONFIG_FILE, 'EM head', em_head.load_head),
         (forecaster.CONFIG_FILE, 'forecaster model', forecaster.load_model))


def float32_arrays(state, source: str) -> dict:
    """
    Return a state dict's tensors as float32 numpy arrays, finite after the conversion.

    CheckpointError for anything else than a mapping of real floating-point tensors, and
    for a value that is not finite once float32 (1e300 in float64 becomes infinite).
    """
    if not isinstance(state, dict) or not all(isinstance(t, torch.Tensor)
                                              for t in state.values()):
        raise CheckpointError(f'{source}: not a state dict of tensors')
    arrays = {}
    for name, tensor in state.items():
        if not tensor.is_floating_point():  # complex, integer, bool
            raise CheckpointError(f'{source}: {name} is {tensor.dtype}; only real '
                                  'floating-point tensors convert to float32')
        array = tensor.detach().to(device='cpu', dtype=torch.float32).numpy()
        if not np.isfinite(array).all():
            raise CheckpointError(f'{source}: {name} has values that are not finite as '
                                  'float32 (the dtype inference uses)')
        arrays[name] = array
    return arrays


def convert_checkpoint(old: str, new: str) -> tuple:
    """
    Write the npz folder ``new`` from the torch-format folder ``old``; return (kind, names).

    ``new`` must not exist yet (or be empty); it appears only once the converted folder
    loads. CheckpointError (one line) for a folder that is not one of the old format, a
    hash that does not match, or weights that do not convert.
    """
    found = [(config_file, kind, load) for config_file, kind, load in KINDS
             if os.path.lexists(os.path.join(old, config_file))]
    if not found:
        raise CheckpointError(f'{old}: neither an EM head ({em_head.CONFIG_FILE}) nor a '
                              f'forecaster model ({forecaster.CONFIG_FILE})')
    config_file, kind, load = found[0]
    if os.path.abspath(old) == os.path.abspath(new):
        raise CheckpointError(f'{new}: give another folder for the converted {kind}')
    if os.path.lexists(new) and not (os.path.isdir(new) and not os.listdir(new)):
        raise CheckpointError(f'{new}: exists; give a new folder')
    weights = os.path.join(old, TORCH_WEIGHTS_FILE)
    if not os.path.lexists(weights):
        raise CheckpointError(f'{old}: no {TORCH_WEIGHTS_FILE}: not of the old format')
    record = read_config_file(os.path.join(old, config_file))
    data = read_bounded(weights, MAX_WEIGHTS_BYTES)
    if hashlib.sha256(data).hexdigest() != record.get('weights_sha256'):
        raise CheckpointError(f'{weights}: contents do not match the hash in {config_file} '
                              '(modified or from another checkpoint)')
    try:
        # A legacy (plain pickle) file makes torch warn about its protocol before the
        # refusal: the refusal is the answer, in one line.
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', UserWarning)
            state = torch.load(io.BytesIO(data), map_location='cpu', weights_only=True)
    except Exception as failure:  # weights_only refuses pickled code: UnpicklingError
        # torch's text goes on to suggest weights_only=False: the first sentence only.
        reason = one_line(failure).split('. ')[0].rstrip('.')
        raise CheckpointError(f'{weights}: refused to load ({reason}): not a plain state '
                              'dict of tensors') from None
    arrays = float32_arrays(state, weights)
    extra = {key: value for key, value in record.items()
             if key not in ('config', 'weights_sha256')}
    parent = os.path.dirname(os.path.abspath(new))
    staging = None
    try:
        os.makedirs(parent, exist_ok=True)
        staging = tempfile.mkdtemp(prefix='.converting-', dir=parent)
        save_checkpoint(staging, config_file, record['config'], arrays, extra)
        load(staging)  # what the node (or the tools) will check, before it is there
        os.replace(staging, new)
    except BaseException as error:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        # The hidden staging folder is ours: the user's error names the path they gave.
        if isinstance(error, OSError):
            raise CheckpointError(f'{new}: cannot write the converted {kind} there '
                                  f'({error.strerror or one_line(error)})') from None
        if isinstance(error, ValueError) and staging is not None and staging in str(error):
            raise CheckpointError(str(error).replace(staging, new)) from None
        raise
    return kind, list(arrays)
