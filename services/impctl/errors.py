"""The one exception of impctl: an error a person must act on, printed in one line."""

from impedance_stack.errors import StackError


class CliError(StackError):
    """Printed as ``impctl: <message>`` on stderr; the process exits with ``code``. Errors of the client
    (``StackError``) are printed the same way."""
