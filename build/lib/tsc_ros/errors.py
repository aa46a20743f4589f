"""The one error for a setting that cannot be used."""


class ConfigError(ValueError):
    """A configuration, parameter or file that cannot be used, with the file (or option), key and
    value that are wrong."""
