"""Bad input as one line and exit code 2: the exception type the CLI turns into that, and an
argparse parser whose usage errors do the same (the CLI's and the scripts'), with the scripts'
argument type for counts."""

import argparse
import sys


class InputError(ValueError):
    """Bad user input: a corrupt file, a missing topic or field, wrong shapes, NaNs, an empty set.

    The message must name the file or field and the problem in one line.
    """


class OneLineParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` whose usage errors are one stderr line, `prog: error: message
    (see prog --help)`, and exit code 2 (no usage block). Its subparsers are of the same class."""

    def error(self, message):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def _whole(text: str, minimum: int) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
    if n < minimum:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {n}")
    return n


def count(text: str) -> int:
    """argparse `type=` for a count: a whole number >= 1 (the scripts' trial, layout and drive counts)."""
    return _whole(text, 1)


def non_negative(text: str) -> int:
    """argparse `type=` for a whole number >= 0 (e.g. a warm-up of no epochs)."""
    return _whole(text, 0)
