"""Bad input as one line and exit code 2: the exception type the CLI turns into that, and an
argparse parser whose usage errors do the same (the experiment scripts')."""

import argparse
import sys


class InputError(ValueError):
    """Bad user input: a corrupt file, a missing topic or field, wrong shapes, NaNs, an empty set.

    The message must name the file or field and the problem in one line.
    """


class OneLineParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` whose usage errors are one stderr line, `prog: message`, and exit
    code 2 (no usage block)."""

    def error(self, message):
        print(f"{self.prog}: {message}", file=sys.stderr)
        sys.exit(2)
