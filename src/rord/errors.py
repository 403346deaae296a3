"""One exception type for every problem a user can fix (bad input, missing weights...).

The CLI turns it into a single line on stderr and exit code 2; library users can catch it.
"""


class RordError(Exception):
    """A user-facing error with a one-line message."""
