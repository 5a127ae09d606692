"""The one exception type for mistakes a user can make and fix."""


class HelmsmanError(Exception):
    """A problem with the user's input (space, flag, file): one sentence naming it and the fix.

    The CLI prints the message alone, without a traceback, and exits non-zero.
    """
