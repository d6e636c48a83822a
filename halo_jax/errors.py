"""The one exception type the CLI turns into a one-line message and exit code 2."""


class InputError(ValueError):
    """Bad user input: a corrupt file, a missing topic or field, wrong shapes, NaNs, an empty set.

    The message must name the file or field and the problem in one line.
    """
