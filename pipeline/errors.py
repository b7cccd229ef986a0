"""InputError, the one user error every package raises: defined in msgs.errors (the contract, which
imports nothing else of the project); this module names the same class for pipeline's modules."""

from msgs.errors import InputError

__all__ = ["InputError"]
