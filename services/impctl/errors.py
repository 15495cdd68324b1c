"""The one exception of impctl: an error a person must act on, printed in one line."""


class CliError(Exception):
    """Printed as ``impctl: <message>`` on stderr; the process exits with ``code``."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code
