"""Exceptions of kecbf_ros: every one says what was got and what is allowed."""


class KecbfError(Exception):
    """Base class of the package's errors."""


class InvalidParameter(KecbfError):
    """A filter, controller or sim parameter breaks its rule."""

    def __init__(self, name: str, value, rule: str):
        self.name, self.value, self.rule = name, value, rule
        super().__init__(f"parameter '{name}' = {value!r} rejected: must be {rule}")


class InvalidInput(KecbfError):
    """A measurement or command cannot be used (wrong size, non-finite, unknown joints)."""


class BagError(KecbfError):
    """A bag cannot be read or written as asked."""
