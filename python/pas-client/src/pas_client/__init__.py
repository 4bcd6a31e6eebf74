"""pas_client — a pure-Python client of the pas piezo stage daemon.

# Layout
- :mod:`pas_client.stage` — :class:`Stage`, the connection: one method per command.
- :mod:`pas_client.errors` — one exception class per error code of the protocol.
- :mod:`pas_client.results` — typed results and events.
- :mod:`pas_client.recording` — :func:`read_recording`: an MCAP recording into numpy
  arrays (needs the ``recording`` extra: mcap, numpy).

Example::

    from pas_client import Stage
    with Stage("127.0.0.1:7700") as stage:
        stage.servo(True)
        print(stage.move(10.0, 5.0).settle_s)
"""

from .errors import (
    ERRORS,
    BadRequest,
    Busy,
    ConnectionLost,
    DaemonError,
    Fault,
    Internal,
    IoError,
    NotFound,
    NotTrained,
    OutOfRange,
    PasError,
    ProtocolError,
    ResponseTimeout,
    ShuttingDown,
    TooLarge,
    Unauthorized,
    UnknownCommand,
)
from .recording import read_recording
from .results import (
    CalibrateResult,
    Event,
    HysteresisResult,
    IdentifyResult,
    MoveResult,
    RecordResult,
    Status,
    TrackResult,
    TrainProgress,
    TrainResult,
    WaveResult,
)
from .stage import (
    COMMANDS,
    DEFAULT_ADDR,
    MAX_WAIT_S,
    MODES,
    Stage,
    default_wave_timeout_s,
    parse_addr,
    sine,
    square,
    table,
    triangle,
    wave_period_s,
)

__version__ = "0.1.0"
