"""One exception type for everything a user can get wrong (bad file, bad cloud, bad option, bad message).

Defined here, with the contract (msgs imports nothing else of the project), and raised by every
package; pipeline.errors names the same class for the method's modules. The CLI turns it into one
line on stderr and a non-zero exit; running nodes log and count it.
"""


class InputError(ValueError):
    """Bad input: the message is a complete sentence meant for the user."""
