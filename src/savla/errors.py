"""One exception type for every mistake a user can fix.

The CLI turns a :class:`SavlaError` into one line on stderr and exit code 2, so bad input never
ends in a traceback. Library code raises it with a message that says what to do.
"""


class SavlaError(Exception):
    """A user-facing error: the message is a single line that says what went wrong and what to do."""


class LearnerLost(SavlaError):
    """A learner actor died during an update; the trainer rewinds to its newest checkpoint."""
