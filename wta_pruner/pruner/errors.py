"""One way to turn an error into the one line a user or a log reads."""


def one_line(error: BaseException) -> str:
    """Describe ``error`` in one line: its type and the first line of its text."""
    text = str(error).strip().splitlines()
    return f'{type(error).__name__}{": " + text[0] if text else ""}'
