"""`Stage`: one connection to a pas daemon, one typed method per protocol command.

The connection is blocking and handles one request at a time, like the protocol itself
(docs/protocol.md, "Framing"): a request's answer is the response line with its ``id``;
event lines read meanwhile are queued and handed out by :meth:`Stage.next_event` (the
waiting methods — :meth:`Stage.train`, ``wait=True`` — consume the events they wait for).
Every read is bounded in time: a request may take ``timeout_s`` plus the time it asks to
wait (a move's ``timeout_s``, a trajectory's duration); past that :class:`ResponseTimeout`
is raised and the connection is closed.

Closing the connection (:meth:`Stage.close`, or leaving a ``with`` block) releases the
control lease, and the daemon stops a move or trajectory that a request of this connection
was still waiting on.
"""

import base64
import collections
import json
import math
import os
import socket
import time

from .errors import ConnectionLost, ProtocolError, ResponseTimeout, error_for
from .results import (
    CalibrateResult,
    Event,
    HysteresisResult,
    IdentifyResult,
    MoveResult,
    RecordResult,
    Status,
    TrackResult,
    WaveResult,
    TrainProgress,
    TrainResult,
    _build,
)

#: The daemon's default address (pas-cli's default too).
DEFAULT_ADDR = "127.0.0.1:7700"

#: Longest line the protocol allows, bytes (newline included); the daemon answers a longer
#: one with `too_large` (:class:`TooLarge`).
MAX_LINE_BYTES = 65536

#: Longest time any waiting command may ask for, s (the protocol's ``MAX_WAIT_S``).
MAX_WAIT_S = 3600.0

#: The modes `mode` accepts.
MODES = ("open", "lffc", "lffc-nn", "pi", "pi-lffc", "pi-nn", "pi-pim")

#: Every protocol command and the method of :class:`Stage` that sends it.
COMMANDS = {
    "auth": "auth",
    "status": "status",
    "move": "move",
    "drive": "drive",
    "mode": "mode",
    "servo": "servo",
    "stop": "stop",
    "reset": "reset",
    "track": "track",
    "wave": "wave",
    "train": "train",
    "train_stop": "train_stop",
    "weights_get": "weights_get",
    "weights_put": "weights_put",
    "save": "save",
    "record_start": "record_start",
    "record_stop": "record_stop",
    "record_list": "record_list",
    "record_fetch": "record_fetch",
    "record_delete": "record_delete",
    "calibrate": "calibrate",
    "identify": "identify",
    "param_list": "param_list",
    "param_get": "param_get",
    "param_set": "param_set",
    "param_save": "param_save",
    "subscribe": "subscribe",
    "unsubscribe": "unsubscribe",
    "record_list": "record_list",
    "record_fetch": "record_fetch",
    "record_delete": "record_delete",
    "stream_start": "stream_start",
    "stream_stop": "stream_stop",
    "reference": "reference",
    "scan": "scan",
}


def parse_addr(addr):
    """``(host, port)`` of ``HOST:PORT`` (``[v6]:PORT`` for IPv6); ValueError otherwise."""
    host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"address {addr!r} is not HOST:PORT (e.g. {DEFAULT_ADDR})")
    return host.strip("[]"), int(port)


def _drop_none(params):
    return {k: v for k, v in params.items() if v is not None}


class Stage:
    """A connection to ``pas-daemon``.

    ``addr`` is ``HOST:PORT`` (default :data:`DEFAULT_ADDR`, or ``$PAS_ADDR``); give the
    daemon's token as ``token`` or ``token_file`` when it was started with one.
    ``timeout_s`` bounds every answer beyond the time a request asks to wait.
    """

    def __init__(self, addr=None, token=None, token_file=None, timeout_s=10.0,
                 connect_timeout_s=5.0):
        addr = addr or os.environ.get("PAS_ADDR") or DEFAULT_ADDR
        self.addr = addr
        self.timeout_s = float(timeout_s)
        self._events = collections.deque()
        self._buf = bytearray()
        self._next_id = 1
        self._sock = None
        host, port = parse_addr(addr)
        self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        try:
            hello = self._read_message(time.monotonic() + connect_timeout_s)
            if hello.get("protocol") != "pas":
                if hello.get("ok") is False:  # "busy": no room for another client
                    err = hello.get("error") or {}
                    raise error_for(err.get("code"), err.get("message"))
                raise ProtocolError(f"{addr} is not a pas daemon: {hello}")
            #: The hello line: protocol version, axes, workspace, rate, auth_required.
            self.hello = hello
            if token_file is not None and token is None:
                with open(token_file, encoding="utf-8") as f:
                    token = f.read().strip()
            if hello.get("auth_required"):
                if token is None:
                    raise ProtocolError("the daemon requires a token (token= or token_file=)")
                self.auth(token)
        except BaseException:
            self.close()
            raise

    # -- the connection ------------------------------------------------------------------

    def close(self):
        """Closes the connection (the daemon releases the lease). Safe to call twice."""
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    @property
    def closed(self):
        """True once closed (by :meth:`close`, a timeout, or the daemon)."""
        return self._sock is None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        self.close()

    @property
    def workspace_um(self):
        """``((x_min, y_min), (x_max, y_max))`` of the hello, µm."""
        w = self.hello["workspace"]
        return tuple(w["min_um"]), tuple(w["max_um"])

    def _read_line(self, deadline):
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                return line
            left = deadline - time.monotonic()
            if left <= 0:
                self.close()
                raise ResponseTimeout(f"no answer from {self.addr} in time")
            self._sock.settimeout(left)
            try:
                chunk = self._sock.recv(65536)
            except socket.timeout:
                continue
            except OSError as e:
                self.close()
                raise ConnectionLost(f"{self.addr}: {e}") from e
            if not chunk:
                self.close()
                raise ConnectionLost(f"{self.addr} closed the connection")
            self._buf += chunk

    def _read_message(self, deadline):
        if self._sock is None:
            raise ConnectionLost("the connection is closed")
        line = self._read_line(deadline)
        try:
            msg = json.loads(line)
        except ValueError as e:
            raise ProtocolError(f"not a JSON line: {line[:200]!r}") from e
        if not isinstance(msg, dict):
            raise ProtocolError(f"not a JSON object: {line[:200]!r}")
        return msg

    def request(self, cmd, wait_s=0.0, **params):
        """Sends ``cmd`` with ``params`` (``None`` values left out) and returns its result
        object; raises the :class:`DaemonError` subclass of the error code on refusal.
        ``wait_s`` is how long the request may legitimately take, beyond ``timeout_s``."""
        if self._sock is None:
            raise ConnectionLost("the connection is closed")
        req_id = self._next_id
        self._next_id += 1
        line = json.dumps({"id": req_id, "cmd": cmd, **_drop_none(params)},
                          allow_nan=False).encode() + b"\n"
        try:
            self._sock.sendall(line)
        except OSError as e:
            self.close()
            raise ConnectionLost(f"{self.addr}: {e}") from e
        deadline = time.monotonic() + self.timeout_s + wait_s
        while True:
            msg = self._read_message(deadline)
            if "event" in msg:
                self._events.append(Event.from_wire(msg))
                continue
            if msg.get("id") != req_id:
                if msg.get("id") is None and msg.get("ok") is False:
                    err = msg.get("error") or {}
                    raise error_for(err.get("code"), err.get("message"), cmd)
                continue
            if msg.get("ok"):
                return msg.get("result")
            err = msg.get("error") or {}
            raise error_for(err.get("code"), err.get("message"), cmd)

    def next_event(self, timeout_s=1.0, name=None, keep_others=False):
        """The next event (of ``name``, or any), or ``None`` when none arrives within
        ``timeout_s``. When ``name`` is given the others before it are dropped, unless
        ``keep_others``: then they stay queued, in order, for the next call."""
        deadline = time.monotonic() + timeout_s
        while True:
            if keep_others and name is not None:
                for i, ev in enumerate(self._events):
                    if ev.name == name:
                        del self._events[i]
                        return ev
            else:
                while self._events:
                    ev = self._events.popleft()
                    if name is None or ev.name == name:
                        return ev
            if time.monotonic() >= deadline:
                return None
            try:
                msg = self._read_message_or_none(deadline)
            except ResponseTimeout:
                return None
            if msg is not None and "event" in msg:
                self._events.append(Event.from_wire(msg))

    def _read_message_or_none(self, deadline):
        # A timeout here is not the connection's fault: keep it open.
        if self._buf.find(b"\n") < 0:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._sock.settimeout(left)
            try:
                chunk = self._sock.recv(65536)
            except socket.timeout:
                return None
            except OSError as e:
                self.close()
                raise ConnectionLost(f"{self.addr}: {e}") from e
            if not chunk:
                self.close()
                raise ConnectionLost(f"{self.addr} closed the connection")
            self._buf += chunk
            if self._buf.find(b"\n") < 0:
                return None
        return self._read_message(deadline)

    # -- commands ------------------------------------------------------------------------

    def auth(self, token):
        """Authenticates the connection (done by the constructor when given a token)."""
        return self.request("auth", token=token)

    def status(self):
        """The :class:`Status` of stage, loop, real-time settings, recorder and lease."""
        return _build(Status, self.request("status"))

    def on_target(self):
        """``(x, y)``: whether each axis is on target (the daemon's settle rule)."""
        return self.status().on_target

    def position_um(self):
        """``(x, y)``, the measured position, µm."""
        return self.status().position_um

    def move(self, x_um=None, y_um=None, wait=True, tolerance_um=None, timeout_s=None):
        """Moves to an absolute target (an axis given ``None`` keeps its target).

        With ``wait`` (the default) it returns once every moved axis is on target, or after
        ``timeout_s`` (daemon default 5 s) with ``settled`` False — check it. Without
        ``wait`` it returns when the move is accepted (``tolerance_um`` and ``timeout_s``
        need ``wait``). ``tolerance_um`` defaults to the daemon's settle window."""
        if not wait:
            return _build(MoveResult, self.request(
                "move", x_um=x_um, y_um=y_um, tolerance_um=tolerance_um,
                timeout_s=timeout_s))
        wait_s = 5.0 if timeout_s is None else float(timeout_s)
        return _build(MoveResult, self.request(
            "move", wait_s=wait_s, x_um=x_um, y_um=y_um, wait=True,
            tolerance_um=tolerance_um, timeout_s=timeout_s))

    def move_relative(self, dx_um=None, dy_um=None, wait=True, tolerance_um=None,
                      timeout_s=None):
        """Moves by a displacement from the current target (the target of a move in
        progress, else where the stage holds; an axis given ``None`` keeps its target), as
        :meth:`move` otherwise; the result's ``target_um`` is the absolute target. A
        displacement that leaves the workspace raises :class:`OutOfRange`."""
        if not wait:
            return _build(MoveResult, self.request(
                "move", x_um=dx_um, y_um=dy_um, relative=True, tolerance_um=tolerance_um,
                timeout_s=timeout_s))
        wait_s = 5.0 if timeout_s is None else float(timeout_s)
        return _build(MoveResult, self.request(
            "move", wait_s=wait_s, x_um=dx_um, y_um=dy_um, relative=True, wait=True,
            tolerance_um=tolerance_um, timeout_s=timeout_s))

    def wait_on_target(self, timeout_s=5.0, poll_s=0.01):
        """Polls :meth:`status` until both axes are on target; True, or False at
        ``timeout_s`` (like PIPython's ``waitontarget``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if all(self.on_target()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)

    def drive(self, duty_x, duty_y):
        """Open-loop duties (0..1) on both axes; the servo goes off."""
        return tuple(self.request("drive", duty=[duty_x, duty_y])["duty"])

    def mode(self, mode):
        """Selects the controller (one of :data:`MODES`); returns the mode in use."""
        return self.request("mode", mode=mode)["mode"]

    def servo(self, on=True):
        """Servo on (bumpless; the only way it goes on) or off (holds the last duty)."""
        return self.request("servo", on=bool(on))["servo"]

    def stop(self):
        """Ends whatever runs and holds the position (needs no lease); the position, µm."""
        return tuple(self.request("stop")["position_um"])

    def reset(self):
        """Clears a latched fault; the servo stays off."""
        return self.request("reset")

    def track(self, shape, frequency_hz, radius_um=None, amplitude_um=None, axes=None,
              center_um=None, cycles=None, wait=True):
        """Runs a ``circle`` (``radius_um``) or ``sine`` (``amplitude_um``, ``axes``)
        trajectory; with ``wait`` a :class:`TrackResult` at its end, else the daemon's
        ``{started, duration_s}`` at once (a ``track_done`` event follows)."""
        duration_s = (1.0 if cycles is None else float(cycles)) / float(frequency_hz)
        result = self.request(
            "track", wait_s=duration_s + 5.0 if wait else 0.0, shape=shape,
            frequency_hz=frequency_hz, radius_um=radius_um, amplitude_um=amplitude_um,
            axes=list(axes) if axes is not None else None,
            center_um=list(center_um) if center_um is not None else None,
            cycles=cycles, wait=wait)
        return _build(TrackResult, result) if wait else result

    def track_circle(self, radius_um, frequency_hz, cycles=None, center_um=None, wait=True):
        """:meth:`track` of a circle."""
        return self.track("circle", frequency_hz, radius_um=radius_um, cycles=cycles,
                          center_um=center_um, wait=wait)

    def track_sine(self, amplitude_um, frequency_hz, axes=None, cycles=None, center_um=None,
                   wait=True):
        """:meth:`track` of a sine on ``axes`` (default both)."""
        return self.track("sine", frequency_hz, amplitude_um=amplitude_um, axes=axes,
                          cycles=cycles, center_um=center_um, wait=wait)

    def wave(self, x=None, y=None, cycles=None, continuous=False, wait=True, timeout_s=None):
        """Runs the wave generator: ``x`` and/or ``y`` a waveform dict (see :func:`sine`,
        :func:`triangle`, :func:`square`, :func:`table`; the other axis holds), both axes
        on one clock, for ``cycles`` periods of the longest axis (default 1) or
        ``continuous``-ly until :meth:`stop`. With ``wait`` a :class:`WaveResult` at its
        end (a continuous wave: when a stop from any connection ends it, ``stopped``); a
        Ctrl-C meanwhile stops the wave and is raised again. Without ``wait``: the daemon's
        ``{started, period_s, duration_s}`` at once (a ``wave_done`` event follows).

        Refused with :class:`OutOfRange` (naming the numbers and what would pass) outside
        the soft limits or beyond half the encoder's maximum speed; nothing moves then."""
        if continuous and cycles is not None:
            raise ValueError("cycles and continuous exclude each other")
        if wait and timeout_s is None:
            # The daemon's own default (it ramps over its track.ramp_cycles).
            n = None if continuous else (1.0 if cycles is None else float(cycles))
            ramp = 0.0 if n is None else float(self.param_get("track.ramp_cycles")["value"])
            period_s = max(wave_period_s(w) for w in (x, y) if w is not None) if (x or y) else 0.0
            wait_s = default_wave_timeout_s(n, period_s, ramp)
        else:
            wait_s = float(timeout_s or 0.0)
        try:
            result = self.request("wave", wait_s=wait_s if wait else 0.0, x=x, y=y,
                                  cycles=cycles, continuous=continuous or None,
                                  wait=wait, timeout_s=timeout_s)
        except KeyboardInterrupt:
            self.stop()
            raise
        return _build(WaveResult, result) if wait else result
    def scan(self, x_um, y_um, lines, line_rate_hz, serpentine=False,
             turnaround_fraction=None, learn=None, wait=True):
        """A raster scan: x traces ``lines`` lines from ``x_um[0]`` to ``x_um[1]`` (with
        ``serpentine`` every other one back) while y steps from ``y_um[0]`` to ``y_um[1]``,
        at ``line_rate_hz`` lines per second. With ``wait`` the daemon's answer at the end:
        ``{lines: [{line, max_error_um, rms_error_um}], max_error_um, rms_error_um, stopped,
        line_speed_um_per_s, duration_s}`` (errors along each line's useful part, per axis,
        µm; when a stop from any connection ends the scan, ``stopped`` and the lines
        measured to their end; ``missing_lines`` names any line whose row the daemon lost);
        else ``{started, duration_s}`` at once (``scan_line_start``, ``scan_line`` and
        ``scan_done`` events follow). A path outside the soft limits or a scan too fast for
        the encoder raises :class:`OutOfRange` naming the numbers; nothing moves then.

        ``learn=N`` runs the raster N times (1 to 100 frames) with a duty correction learned
        frame by frame (continuing from the one the daemon holds for this raster and mode;
        needs a mode with the PI): the answer's ``lines`` and errors are the last frame's,
        and ``frames`` has a row per frame ``{frame, max_error_um, rms_error_um,
        peak_correction_duty}`` (a ``scan_frame`` event each)."""
        frames = 1 if learn is None else max(int(learn), 1)
        duration_s = float(lines) / float(line_rate_hz) * frames
        return self.request(
            "scan", wait_s=2.0 * duration_s + 60.0 * frames if wait else 0.0,
            x_um=[float(x_um[0]), float(x_um[1])], y_um=[float(y_um[0]), float(y_um[1])],
            lines=int(lines), line_rate_hz=line_rate_hz,
            serpentine=True if serpentine else None,
            turnaround_fraction=turnaround_fraction,
            learn=None if learn is None else int(learn), wait=wait)

    def train(self, budget_s, axes=None, variant=None, progress=None, wait=True,
              timeout_s=None):
        """Trains the NN feedforward on the live loop for ``budget_s`` s of loop time.

        ``progress``, if given, is called with each :class:`TrainProgress` (the SSE per
        axis). With ``wait`` it returns the :class:`TrainResult` of the ``train_done``
        event (within ``timeout_s``, default twice the budget plus 60 s); a Ctrl-C meanwhile
        stops the training (the weights learnt so far stay) and is raised again. Without
        ``wait``: the daemon's ``{started, budget_s, fresh_layout}``."""
        started = self.request("train", budget_s=budget_s,
                               axes=list(axes) if axes is not None else None,
                               variant=variant)
        if not wait:
            return started
        limit_s = 2.0 * float(budget_s) + 60.0 if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + limit_s
        try:
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ResponseTimeout(f"training did not end within {limit_s:.0f} s")
                ev = self.next_event(timeout_s=min(left, 1.0))
                if ev is None:
                    continue
                if ev.name == "train_progress":
                    if progress is not None:
                        progress(_build(TrainProgress, ev.raw))
                elif ev.name == "train_done":
                    return _build(TrainResult, ev.raw)
                elif ev.name == "fault":
                    raise error_for("fault", f"fault during training: {ev.raw.get('fault')}",
                                    "train")
        except KeyboardInterrupt:
            if not self.closed:
                self.train_stop()
            raise

    def train_stop(self):
        """Stops a training; the weights learnt so far stay."""
        return self.request("train_stop")

    def weights_get(self):
        """The weights document in use (a dict)."""
        return self.request("weights_get")

    def weights_put(self, weights):
        """Validates and loads a weights document; refused ones leave the weights in use."""
        return self.request("weights_put", weights=weights)

    def save(self):
        """The daemon saves the weights in use into its state directory; returns the path."""
        return self.request("save")["path"]

    def save_weights(self, path):
        """Fetches the weights document and writes it to ``path`` (atomically). Raises
        :class:`NotTrained` when it holds nothing worth a file — no trained networks, no
        learned correction and no hysteresis model — as :meth:`save` does."""
        doc = self.weights_get()
        if not (doc.get("trained") or doc.get("learned") or doc.get("hysteresis")):
            raise error_for("not_trained", "nothing to save: the compensator is untrained and "
                            "no learned correction or hysteresis model is held (train it, "
                            "learn a trajectory, run calibrate(hysteresis=True), or load "
                            "weights first)", "weights_get")
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return path

    def load_weights(self, path):
        """Sends the weights document in ``path`` (the daemon validates it)."""
        with open(path, encoding="utf-8") as f:
            return self.weights_put(json.load(f))

    def record_start(self, name, decimation=None):
        """Starts an MCAP recording ``name`` in the daemon's record directory."""
        return _build(RecordResult, self.request("record_start", name=name,
                                                 decimation=decimation))

    def record_stop(self):
        """Finishes the recording: its path on the daemon's host and sample counts."""
        return _build(RecordResult, self.request("record_stop"))

    def record_list(self):
        """The recordings in the daemon's record directory: dicts of ``name``,
        ``size_bytes``, ``modified_unix_s`` and ``recording`` (the one being written)."""
        return self.request("record_list")["recordings"]

    def record_fetch(self, name, path=None, max_bytes=None):
        """Fetches the recording ``name`` chunk by chunk (memory: one chunk) into ``path``
        (default: ``name`` in the current directory; written to a temporary file and renamed
        when complete). Returns the local path. Raises :class:`ProtocolError` if the file
        changes size meanwhile (deleted and recorded again under the same name)."""
        file_name = name if name.endswith(".mcap") else f"{name}.mcap"
        path = os.fspath(path) if path is not None else file_name
        tmp = f"{path}.part{os.getpid()}"
        offset, size = 0, None
        try:
            with open(tmp, "wb") as out:
                while True:
                    chunk = self.request("record_fetch", name=name, offset=offset,
                                         max_bytes=max_bytes)
                    if size is None:
                        size = chunk["size_bytes"]
                    if chunk["size_bytes"] != size or chunk["offset"] != offset:
                        raise ProtocolError(
                            f"recording {name} changed while it was fetched "
                            f"(size {size} -> {chunk['size_bytes']}); fetch it again")
                    data = base64.b64decode(chunk["data_b64"], validate=True)
                    out.write(data)
                    offset += len(data)
                    if chunk["eof"]:
                        break
                    if not data:
                        raise ProtocolError(f"empty chunk at {offset} before the end of {name}")
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    def record_delete(self, name):
        """Deletes the recording ``name`` on the daemon (not the one being written)."""
        return self.request("record_delete", name=name)

    def stream_start(self, decimation=None, fields=None):
        """Live samples from now on, one tick in ``decimation``, of ``fields`` (default all;
        e.g. ``["position_um", "duty"]``) besides ``t_s``: ``samples`` events, read with
        :meth:`next_samples`. A reader too slow loses batches (counted in their
        ``dropped``), never the control loop's time."""
        return self.request("stream_start", decimation=decimation,
                            fields=list(fields) if fields is not None else None)

    def next_samples(self, timeout_s=1.0):
        """The next ``samples`` batch (a dict: ``first_tick``, ``decimation``, ``dropped``,
        ``t_s`` and one list per field), or ``None`` within ``timeout_s``. Other events that
        arrive meanwhile stay queued for :meth:`next_event`."""
        ev = self.next_event(timeout_s=timeout_s, name="samples", keep_others=True)
        return None if ev is None else ev.raw

    def stream_stop(self):
        """Ends the stream: ``{delivered, dropped}`` samples of it."""
        return self.request("stream_stop")

    def calibrate(self, wait=True, timeout_s=None, hysteresis=False, axis=None):
        """Measures the LFFC's boundary pairs (paper eqs 1–2) and applies them; a
        :class:`CalibrateResult`.

        With ``hysteresis``: instead, sweeps the axes through nested closed-loop ramps over
        the workspace (about 6 s) and fits the hysteresis model whose inverse is the
        feedforward of mode ``pi-pim``; a :class:`HysteresisResult` with the fit's residual
        per axis. ``axis`` (``"x"``, ``"y"`` or a list of them; default both) sweeps and
        refits only those, the other keeps its model. Needs ``wait``."""
        axes = None
        if axis is not None:
            axes = [axis] if isinstance(axis, str) else list(axis)
            if not axes or any(a not in ("x", "y") for a in axes):
                raise ValueError(f"axis must be 'x', 'y' or a list of them, not {axis!r}")
            if not hysteresis:
                raise ValueError("axis is for hysteresis=True; the LFFC calibration "
                                 "measures both axes")
        if hysteresis and not wait:
            raise ValueError("hysteresis=True needs wait=True (the daemon fits the model "
                             "when the sweep ends)")
        if not wait:
            return self.request("calibrate", wait=False)
        wait_s = 60.0 if timeout_s is None else float(timeout_s)
        if hysteresis:
            return _build(HysteresisResult, self.request(
                "calibrate", wait_s=wait_s, timeout_s=timeout_s, hysteresis=True,
                axes=axes))
        return _build(CalibrateResult, self.request("calibrate", wait_s=wait_s,
                                                    timeout_s=timeout_s))

    def reference(self, axes=None, timeout_s=None):
        """Finds the zero of incremental encoders (an open-loop ramp to the actuator's stop,
        a wait for creep, the position there read as ``stop_um``); waits for the end and
        returns ``{axes, shift_um, position_um, referenced}``. Until an axis is referenced,
        absolute moves, tracks, training and calibration are refused for it."""
        # Without timeout_s the daemon applies its own (from its [stage.reference]) and
        # answers when it passes; wait up to the longest the protocol allows.
        wait_s = 3600.0 if timeout_s is None else float(timeout_s)
        return self.request("reference", wait_s=wait_s,
                            axes=list(axes) if axes is not None else None,
                            timeout_s=timeout_s)

    def identify(self, axes=None, apply=False, timeout_s=None):
        """Identifies the axes' dynamics where the stage holds (10–20 s per axis)."""
        wait_s = 180.0 if timeout_s is None else float(timeout_s)
        return _build(IdentifyResult, self.request(
            "identify", wait_s=wait_s, axes=list(axes) if axes is not None else None,
            apply=apply or None, timeout_s=timeout_s))

    def param_list(self):
        """Every runtime parameter: a list of dicts with ``name``, ``value``, ``unit``,
        ``type``, ``range`` (text: ``[0, 0.1]``, ``(0, 3050]``), ``min``/``max`` (numbers),
        ``choices`` (switches and choices), ``doc`` and ``blocked_by`` (the activities that
        refuse a set)."""
        return self.request("param_list")["params"]

    def param_get(self, name):
        """The runtime parameter ``name`` (dotted, e.g. ``"x.pi.kp"``), as in
        :meth:`param_list`; :class:`NotFound` for an unknown name."""
        return self.request("param_get", name=name)

    def param_set(self, name, value):
        """Sets the runtime parameter ``name`` to ``value`` (a number, a bool, or a choice's
        name) at a tick boundary, bumplessly; returns ``{"name", "old", "new", "t_s"}``.
        Needs the control lease; :class:`BadRequest` naming the range for a bad value
        (nothing changes), :class:`Busy` while an activity that depends on it runs."""
        if isinstance(value, float) and not math.isfinite(value):
            # JSON has no NaN: sent as text, the daemon refuses it with the range.
            value = str(value)
        return self.request("param_set", name=name, value=value)

    def param_save(self):
        """Keeps the current values of the parameters set since the daemon's start (and of
        those saved before) in its state directory, loaded at its next start over its config
        file; the others stay the config's: ``{"path", "params"}``."""
        return self.request("param_save")

    def subscribe(self, rate_hz):
        """``status`` events at ``rate_hz`` (0.1..1000) from now on; see :meth:`next_event`."""
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz)):
            raise ValueError("rate_hz must be a finite number")
        return self.request("subscribe", rate_hz=rate_hz)["rate_hz"]

    def unsubscribe(self):
        """Stops the ``status`` events."""
        return self.request("unsubscribe")


def _waveform(shape, offset_um, phase_deg, **fields):
    return _drop_none({"shape": shape, "offset_um": offset_um, "phase_deg": phase_deg,
                       **fields})


def wave_period_s(waveform):
    """The period of a :meth:`Stage.wave` waveform, s: a table's points over its rate, else
    one over the frequency."""
    if waveform.get("shape") == "table":
        return len(waveform.get("points_um") or ()) / float(waveform["rate_hz"])
    return 1.0 / float(waveform["frequency_hz"])


def default_wave_timeout_s(cycles, period_s, ramp_cycles):
    """The daemon's default ``timeout_s`` of a waiting wave, s — the same formula as
    ``pas_protocol::default_wave_timeout_s``: ``cycles`` periods of ``period_s`` ramped in
    and out over ``ramp_cycles`` periods each, twice that plus a minute (the approach), at
    most :data:`MAX_WAIT_S`; a continuous wave (``cycles`` None) :data:`MAX_WAIT_S`."""
    if cycles is None:
        return MAX_WAIT_S
    t = 2.0 * (cycles + 2.0 * ramp_cycles) * period_s + 60.0
    return min(t, MAX_WAIT_S) if math.isfinite(t) else MAX_WAIT_S


def sine(amplitude_um, frequency_hz, offset_um=None, phase_deg=None):
    """A :meth:`Stage.wave` waveform: ``offset + A·sin(2πft + phase)`` (offset default: the
    workspace's centre)."""
    return _waveform("sine", offset_um, phase_deg, amplitude_um=amplitude_um,
                     frequency_hz=frequency_hz)


def triangle(amplitude_um, frequency_hz, offset_um=None, phase_deg=None):
    """A :meth:`Stage.wave` waveform: a triangle between ``offset ± A``."""
    return _waveform("triangle", offset_um, phase_deg, amplitude_um=amplitude_um,
                     frequency_hz=frequency_hz)


def square(amplitude_um, frequency_hz, rise_s=None, offset_um=None, phase_deg=None):
    """A :meth:`Stage.wave` waveform: ``offset ± A`` with minimum-jerk edges of ``rise_s``
    (default a tenth of the period, at most half of it)."""
    return _waveform("square", offset_um, phase_deg, amplitude_um=amplitude_um,
                     frequency_hz=frequency_hz, rise_s=rise_s)


def table(points_um, rate_hz, offset_um=None, phase_deg=None):
    """A :meth:`Stage.wave` waveform: ``points_um`` (2 to 1024 positions, any sequence of
    numbers, a numpy array too) played at ``rate_hz`` points per second and repeated,
    joined by a monotone cubic through every point."""
    return _waveform("table", offset_um, phase_deg, points_um=[float(p) for p in points_um],
                     rate_hz=rate_hz)
