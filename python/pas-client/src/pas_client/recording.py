"""Reading a pas recording (MCAP, JSON messages) into numpy arrays.

Needs the ``recording`` extra (``pip install './python/pas-client[recording]'``: the
``mcap`` reader, numpy, and the lz4/zstd codecs for compressed chunks). The file is one
from the daemon's record directory, fetched or copied to this host.
"""

import json
from dataclasses import dataclass, field
from typing import Any, Dict, List

#: Channel of the per-tick samples.
SAMPLE_TOPIC = "/pas/sample"
#: Channel of the events.
EVENT_TOPIC = "/pas/event"
#: Sample members that are ``[x, y]`` pairs (arrays of shape ``(n, 2)``).
XY_FIELDS = ("reference_um", "position_um", "duty", "lffc", "nn", "p", "i", "turning_um")


@dataclass
class Recording:
    """A recording's samples as arrays (``t_s`` of shape ``(n,)``, each of
    :data:`XY_FIELDS` of shape ``(n, 2)``, ``servo``/``training`` booleans, ``mode`` and
    ``fault`` lists) and its events (dicts, in order)."""

    t_s: Any
    reference_um: Any
    position_um: Any
    duty: Any
    lffc: Any
    nn: Any
    p: Any
    i: Any
    turning_um: Any
    servo: Any
    training: Any
    mode: List[str]
    fault: List[Any]
    events: List[Dict[str, Any]] = field(default_factory=list)

    def __len__(self):
        return len(self.t_s)

    @property
    def error_um(self):
        """``reference_um - position_um``, shape ``(n, 2)``."""
        return self.reference_um - self.position_um


def read_recording(path):
    """Reads the recording at ``path`` (compressed or not; a file cut short by a killed
    daemon reads up to its last flush)."""
    try:
        import numpy as np
        from mcap.reader import make_reader
    except ImportError as e:
        raise ImportError(
            "read_recording needs the `recording` extra: "
            "pip install './python/pas-client[recording]'") from e
    cols = {name: [] for name in ("t_s", *XY_FIELDS, "servo", "training", "mode", "fault")}
    events = []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(
                topics=[SAMPLE_TOPIC, EVENT_TOPIC]):
            obj = json.loads(message.data)
            if channel.topic == EVENT_TOPIC:
                events.append(obj)
                continue
            for name, column in cols.items():
                column.append(obj[name])
    xy = {name: np.asarray(cols[name], dtype=float).reshape(-1, 2) for name in XY_FIELDS}
    return Recording(
        t_s=np.asarray(cols["t_s"], dtype=float),
        servo=np.asarray(cols["servo"], dtype=bool),
        training=np.asarray(cols["training"], dtype=bool),
        mode=cols["mode"],
        fault=cols["fault"],
        events=events,
        **xy,
    )
