"""The one exception type that the CLI turns into a one-line message.

Library code raises :class:`NicepipeError` for anything a user can fix (a missing file, a bad
value); the message must name the file or value at fault. Anything else reaching the CLI is a
bug and is reported as such (with a traceback under ``-v``).
"""


class NicepipeError(Exception):
    """A user-facing error: its message is printed as one line, exit status 1."""
