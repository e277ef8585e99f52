"""The one exception of the bag core: its message says what is wrong with which bag or topic."""


class BagError(RuntimeError):
    """A bag cannot be written or read (missing, truncated, corrupt, unknown type, closed)."""
