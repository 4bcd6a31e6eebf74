#!/usr/bin/env python3
"""A tour of the stage from Python, cell by cell: move, track a circle while recording it,
fetch the recording, read it into numpy arrays and plot it with matplotlib.

    pip install './python/pas-client[recording]' matplotlib
    python3 docs/examples/stage_tour.py --addr 127.0.0.1:7700 --out tour.png

Needs a running daemon (`pas-daemon`, docs/guide.md), on this host or another: the recording
is fetched over the protocol. Every `# %%` starts a cell (Jupyter, VS Code and Spyder run them one by one).
"""

# %% Connect, switch the servo on, move and wait until on target
import argparse

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt

from pas_client import OutOfRange, Stage, read_recording

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--addr", default="127.0.0.1:7700", help="the daemon's HOST:PORT")
ap.add_argument("--out", default="tour.png", help="the figure to write (.png or .svg)")
ap.add_argument("--name", default="tour", help="the recording's name on the daemon")
ap.add_argument("--mcap", default="tour.mcap", help="where to write the fetched recording")
args = ap.parse_args()

stage = Stage(args.addr)
stage.servo(True)
moved = stage.move(10.0, 5.0, timeout_s=5)
print(f"moved to {moved.position_um} µm, settled in {moved.settle_s * 1e3:.1f} ms")
try:
    stage.move(40.0, 5.0)
except OutOfRange as e:
    print(f"refused as expected: {e.message}")

# %% Track a circle while recording it
stage.record_start(args.name)
track = stage.track_circle(radius_um=5.0, frequency_hz=2.0, cycles=2, center_um=(9.0, 9.0))
rec = stage.record_stop()
print(f"circle: max error {max(track.max_error_um):.3f} µm, "
      f"RMS {max(track.rms_error_um):.3f} µm; {rec.samples_written} samples")

# %% Fetch the recording (in chunks, over the protocol) and delete it on the daemon
local = stage.record_fetch(args.name, args.mcap)
stage.record_delete(args.name)
stage.close()

# %% Read the recording into numpy arrays
data = read_recording(local)
t = data.t_s - data.t_s[0]
print(f"{len(data)} samples over {t[-1]:.2f} s; "
      f"largest |error| {abs(data.error_um).max():.3f} µm")

# %% Plot: the path in the plane, and each axis's error against time
fig, (xy, err) = plt.subplots(1, 2, figsize=(10, 4.5), constrained_layout=True)
xy.plot(data.reference_um[:, 0], data.reference_um[:, 1], "--", lw=1, label="reference")
xy.plot(data.position_um[:, 0], data.position_um[:, 1], lw=1, label="position")
xy.set(xlabel="x (µm)", ylabel="y (µm)", aspect="equal", title="circle, 5 µm at 2 Hz")
xy.legend(loc="upper right", fontsize="small")
for axis, name in enumerate("xy"):
    err.plot(t, data.error_um[:, axis], lw=0.8, label=f"{name} error")
err.set(xlabel="time (s)", ylabel="reference − position (µm)", title="tracking error")
err.legend(loc="upper right", fontsize="small")
fig.savefig(args.out, dpi=120)
print(f"wrote {args.out}")
