"""The one table formatter of the command line: fixed-width text columns."""

from typing import Sequence


def format_table(header: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1) -> str:
    """
    Lay out text cells in columns as wide as their widest cell, a dashed rule under the header.

    The first ``left`` columns are left-aligned (names), the others right-aligned
    (numbers); cells are strings, formatted by the caller.
    """
    lines = [list(map(str, header))] + [list(map(str, row)) for row in rows]
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]

    def join(cells):
        return '  '.join(cell.ljust(width) if index < left else cell.rjust(width)
                         for index, (cell, width) in enumerate(zip(cells, widths))).rstrip()
    return '\n'.join([join(lines[0]), '  '.join('-' * w for w in widths)]
                     + [join(line) for line in lines[1:]])


def format_candidates(candidates: Sequence[dict], methods: Sequence[str]) -> str:
    """Lay out a fit's candidates ({name, brier_min_fde: {method: score}}) per method."""
    return format_table(['candidate'] + list(methods),
                        [[row['name']] + [f'{row["brier_min_fde"][m]:.3f}' for m in methods]
                         for row in candidates])
