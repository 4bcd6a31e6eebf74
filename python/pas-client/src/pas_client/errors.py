"""The daemon's error codes as exception classes, one per code.

A refused or failed request raises the subclass of :class:`DaemonError` for its `code`
(the stable codes of `crates/pas-protocol/src/error.rs`, listed in docs/protocol.md); a code
this version does not know raises :class:`DaemonError` itself. Trouble below the protocol
(no connection, a closed one, no answer in time, a line that is not the protocol) raises
:class:`ConnectionLost`, :class:`ResponseTimeout` or :class:`ProtocolError`.
"""


class PasError(Exception):
    """Base of every exception this package raises."""


class DaemonError(PasError):
    """The daemon answered a request with ``ok: false``.

    ``code`` is the stable machine code, ``message`` the daemon's explanation, ``cmd`` the
    command that was refused (``None`` for a line answered with ``id: null``).
    """

    #: The wire code of the class (``None`` on the base: any code).
    code_name = None

    def __init__(self, code, message, cmd=None):
        self.code = code
        self.message = message
        self.cmd = cmd
        where = f"{cmd}: " if cmd else ""
        super().__init__(f"{where}{code}: {message}")


class BadRequest(DaemonError):
    """Malformed parameters, or a command that makes no sense now (servo off, mode open)."""

    code_name = "bad_request"


class UnknownCommand(DaemonError):
    """The daemon knows no such command (an older daemon)."""

    code_name = "unknown_command"


class OutOfRange(DaemonError):
    """A target outside the workspace, a duty outside [0, 1], a rate outside its bounds."""

    code_name = "out_of_range"


class Busy(DaemonError):
    """Another connection holds the lease, the stage is busy, or a stop ended the wait."""

    code_name = "busy"


class Fault(DaemonError):
    """A fault is latched; :meth:`pas_client.Stage.reset` clears it."""

    code_name = "fault"


class NotTrained(DaemonError):
    """The command needs NN weights that are not trained or loaded."""

    code_name = "not_trained"


class IoError(DaemonError):
    """A file operation of the daemon failed (recording, saving weights)."""

    code_name = "io"


class NotFound(DaemonError):
    """The recording ``record_fetch`` or ``record_delete`` names is not on the daemon."""

    code_name = "not_found"


class Unauthorized(DaemonError):
    """The daemon needs a token and this connection has none or a wrong one."""

    code_name = "unauthorized"


class TooLarge(DaemonError):
    """The request line was longer than the protocol's limit (65 536 bytes)."""

    code_name = "too_large"


class ShuttingDown(DaemonError):
    """The daemon is stopping and takes no more commands."""

    code_name = "shutting_down"


class Internal(DaemonError):
    """A bug in the daemon."""

    code_name = "internal"


#: Exception class of every code the daemon sends.
ERRORS = {
    cls.code_name: cls
    for cls in (
        BadRequest,
        UnknownCommand,
        OutOfRange,
        Busy,
        Fault,
        NotTrained,
        IoError,
        NotFound,
        Unauthorized,
        TooLarge,
        ShuttingDown,
        Internal,
    )
}


def error_for(code, message, cmd=None):
    """The exception for a failed response's ``error`` member."""
    return ERRORS.get(code, DaemonError)(code, message, cmd)


class ProtocolError(PasError):
    """The peer sent something that is not the pas protocol."""


class ConnectionLost(ProtocolError):
    """The connection closed (the daemon stopped, or closed it) before the answer."""


class ResponseTimeout(ProtocolError):
    """No answer within the time allowed; the connection is closed (its state is unknown)."""
