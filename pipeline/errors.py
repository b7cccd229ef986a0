"""One exception type for everything a user can get wrong (bad file, bad cloud, bad option).

The CLI turns it into one line on stderr and a non-zero exit; running nodes log and count it.
"""


class InputError(ValueError):
    """Bad input: the message is a complete sentence meant for the user."""
