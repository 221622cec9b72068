"""The one exception type for bad input: its message is shown to the user as a single line."""


class InputError(Exception):
    """Bad user input (a missing or corrupt file, an unusable setting): names the input and
    what to do. The CLI prints it as ``error: <message>`` and exits with status 2."""
