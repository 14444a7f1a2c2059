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


# A fit's candidate figures shown per method: (key, title, format).
CANDIDATE_FIGURES = (('brier_min_fde', 'brier', '.3f'), ('min_fde', 'minFDE', '.3f'),
                     ('nll', 'NLL', '.2f'), ('ece', 'ECE', '.3f'))
GUARDED_FIGURES = ('brier_min_fde', 'min_fde', 'nll')  # the figures with a guard's bound


def format_candidates(candidates: Sequence[dict], methods: Sequence[str],
                      chosen: str = '') -> str:
    """
    Lay out a fit's candidates ({name, metric: {method: figure}}): figures per method.

    A figure a candidate does not have shows as '-'; ``chosen`` marks that row with '*'.
    Where rows have the guard's bounds ({'bound': {metric: {method: bound}}}), each
    guarded figure has its bound beside it (how much worse than no head it may be at the
    guard's confidence); where they have a ``verdict``, it is the last column.
    """
    bounded = any('bound' in row for row in candidates)
    verdicts = any('verdict' in row for row in candidates)
    header = ['candidate']
    for m in methods:
        for key, title, _ in CANDIDATE_FIGURES:
            header.append(f'{m} {title}')
            if bounded and key in GUARDED_FIGURES:
                header.append('bound')
    if verdicts:
        header.append('verdict')
    rows = []
    for row in candidates:
        cells = [('* ' if row['name'] == chosen else '  ') + row['name']]
        for m in methods:
            for key, _, spec in CANDIDATE_FIGURES:
                value = row.get(key, {}).get(m)
                cells.append('-' if value is None else f'{value:{spec}}')
                if bounded and key in GUARDED_FIGURES:
                    bound = row.get('bound', {}).get(key, {}).get(m)
                    cells.append('-' if bound is None else f'{bound:+{spec}}')
        if verdicts:
            cells.append(row.get('verdict', ''))
        rows.append(cells)
    return format_table(header, rows)
