"""The one exception type for mistakes a user can fix (bad data, bad options, missing files).

The CLI prints it as a single line and exits non-zero; anything else is a bug and keeps its traceback.
"""


class SeqrlError(Exception):
    """A user-facing error: the message names what is wrong and, where it helps, what to do."""
