"""The one exception type that reaches a user as a single line on stderr."""


class FomtoolError(Exception):
    """Bad input or an unusable workspace: the message is what the user reads."""
