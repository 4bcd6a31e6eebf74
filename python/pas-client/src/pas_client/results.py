"""Typed results and events of the protocol (docs/protocol.md, "Commands" and "Events").

Each result is a frozen dataclass built from the response's ``result`` object; members the
dataclass does not name (a newer daemon's additions) are kept in ``raw``, the whole object.
"""

from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional, Tuple

XY = Tuple[float, float]


def _build(cls, obj):
    """``cls`` from the wire object ``obj``: its named members, the whole object as ``raw``."""
    names = {f.name for f in fields(cls)} - {"raw"}
    kwargs = {}
    for name in names:
        wire = "loop" if name == "loop_" else name
        value = obj.get(wire)
        if isinstance(value, list) and all(not isinstance(v, (dict, list)) for v in value):
            value = tuple(value)
        kwargs[name] = value
    return cls(raw=obj, **kwargs)


@dataclass(frozen=True)
class Status:
    """The status object: stage, loop timing, real-time settings, recorder and lease."""

    position_um: XY
    reference_um: XY
    target_um: XY
    duty: XY
    mode: str
    servo: bool
    fault: Optional[str]
    training: bool
    trained: bool
    on_target: Tuple[bool, bool]
    activity: str
    t_s: float
    loop_: Dict[str, Any]
    rt: Dict[str, Any]
    recording: Dict[str, Any]
    plant: str
    lease_held: bool
    lease_yours: bool
    clients: int
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class MoveResult:
    """A move's answer: ``settled`` False when ``timeout_s`` passed first (not an error)."""

    position_um: XY
    target_um: XY
    settled: bool
    elapsed_s: float
    settle_s: Optional[float]
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class TrackResult:
    """A finished trajectory's tracking error per axis."""

    max_error_um: XY
    rms_error_um: XY
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class WaveResult:
    """A finished (or stopped) wave: the error per axis over its measured cycles."""

    max_error_um: XY
    rms_error_um: XY
    cycles: float
    stopped: bool
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class TrainResult:
    """A finished training: why it ended (``budget``, ``requested``, ...) and the last SSE."""

    reason: str
    sse: XY
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class TrainProgress:
    """A ``train_progress`` event: the SSE per axis (µm², eqs 18–19)."""

    sse: XY
    measurements: int
    elapsed_s: float
    t_s: float
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class RecordResult:
    """A recording on the daemon's host: its path, samples written and dropped."""

    path: str
    samples_written: int
    dropped_samples: int
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class CalibrateResult:
    """The measured LFFC boundary pairs per axis."""

    lffc: List[Dict[str, Any]]
    applied: bool
    max_error_um: XY
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class HysteresisResult:
    """The hysteresis sweep and fit of mode ``pi-pim`` (``calibrate`` with ``hysteresis``):
    per axis the fit (``{rms_um, max_um, samples, grid}``, the residual in µm) or ``None``
    for an axis not swept, the samples the sweep recorded, and per axis whether a model is
    held now (``pi-pim`` needs both)."""

    hysteresis: List[Optional[Dict[str, Any]]]
    sweep_samples: int
    applied: bool
    held: Tuple[bool, bool]
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class IdentifyResult:
    """The identification of each axis (see docs/protocol.md, ``identify``)."""

    axes: List[Dict[str, Any]]
    stopped: Optional[str]
    applied: bool
    raw: Dict[str, Any] = field(repr=False, compare=False)


@dataclass(frozen=True)
class Event:
    """Any event line: its name, its loop time (None for some), the whole object."""

    name: str
    t_s: Optional[float]
    raw: Dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_wire(cls, obj):
        return cls(name=obj.get("event"), t_s=obj.get("t_s"), raw=obj)

    def __getitem__(self, key):
        return self.raw[key]
