"""The one exception type for mistakes a user can make (bad input, bad files).

The command line turns it into a single ``ucap: error: ...`` line and a
non-zero exit; library users can catch it.
"""


class UcapError(Exception):
    """A user-facing error with a message that says what to fix."""
