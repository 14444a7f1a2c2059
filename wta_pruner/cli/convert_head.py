"""``wta_pruner convert-head``: a head (or model) folder of weights.pt to weights.npz."""

import sys


def run_convert_head(args, out=sys.stdout) -> int:
    """Run ``convert-head``."""
    from wta_pruner.workbench.torch_checkpoint import convert_checkpoint
    kind, names = convert_checkpoint(args.folder, args.out)
    print(f'converted the {kind} {args.folder} -> {args.out} ({len(names)} float32 arrays '
          'in weights.npz, checked as the node loads it)', file=out)
    return 0


def add_convert_head_command(sub) -> None:
    """Register ``convert-head`` on the ``wta_pruner`` parser."""
    parser = sub.add_parser(
        'convert-head', help='convert an EM head (or forecaster) folder of the old torch '
        'format (weights.pt) to weights.npz')
    parser.add_argument('folder', help='folder with head.json (or config.json) and weights.pt')
    parser.add_argument('--out', required=True, help='new folder to write')
    parser.set_defaults(func=run_convert_head)
