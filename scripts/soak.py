#!/usr/bin/env python3
"""Soak test of the default daemon on a loaded host: the embedded default (simulated stage),
idle for IDLE_S, then `pas-cli train --seconds TRAIN_S`, while a CPU-bound build runs beside
it the whole time (`cargo build --release` of this workspace into a scratch target directory,
cleaned and rebuilt in a loop). It passes when the daemon never faults and the training
completes; it prints the loop's figures (ticks, missed deadlines, stalls, the longest stall,
lateness) at the end of each phase.

Usage (from the workspace root, after `cargo build --release`):
    python3 scripts/soak.py [IDLE_S=600] [TRAIN_S=300]
`PAS_SOAK_BIN_DIR` names another directory holding the two binaries. Not part of `cargo test` (it takes IDLE_S + TRAIN_S of wall time by design)."""
import json, os, shutil, signal, socket, subprocess, sys, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.environ.get("PAS_SOAK_BIN_DIR", os.path.join(ROOT, "target/release"))
DAEMON = os.path.join(BIN, "pas-daemon")
CLI = os.path.join(BIN, "pas-cli")
idle_s = float(sys.argv[1]) if len(sys.argv) > 1 else 600.0
train_s = float(sys.argv[2]) if len(sys.argv) > 2 else 300.0
for b in (DAEMON, CLI):
    if not os.path.exists(b):
        sys.exit(f"{b} is missing: run `cargo build --release` first")

tmp = tempfile.mkdtemp(prefix="pas-soak-")
daemon = subprocess.Popen(
    [DAEMON, "--listen", "127.0.0.1:0", "--record-dir", f"{tmp}/rec", "--state-dir", f"{tmp}/state"],
    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
addr = None
deadline = time.monotonic() + 30
while addr is None and time.monotonic() < deadline:
    line = daemon.stdout.readline()
    if "listening on" in line:
        addr = line.rsplit("listening on", 1)[1].split()[0]
if addr is None:
    daemon.kill()
    sys.exit("the daemon did not say where it listens")
# Keep reading the daemon's log so that it never blocks on a full pipe.
log = []
import threading
for pipe in (daemon.stdout, daemon.stderr):
    threading.Thread(target=lambda p=pipe: [log.append(l) for l in p], daemon=True).start()

host, port = addr.rsplit(":", 1)


def status():
    with socket.create_connection((host, int(port)), timeout=5) as c:
        f = c.makefile("rw")
        f.readline()
        f.write(json.dumps({"id": 1, "cmd": "status"}) + "\n")
        f.flush()
        for _ in range(1000):
            o = json.loads(f.readline())
            if o.get("id") == 1:
                return o["result"]
    raise RuntimeError("no status response")


def report(phase, st):
    lp = st["loop"]
    print(f"{phase}: t_s {st['t_s']:.1f}, ticks {lp['ticks']}, missed {lp['missed_deadlines']} "
          f"({1e4 * lp['missed_deadlines'] / max(lp['ticks'], 1):.1f} per 10k), stalls {lp['stalls']}, "
          f"longest stall {lp['longest_stall_ms']:.1f} ms, lateness {lp['lateness_us']} µs, "
          f"recent {lp.get('recent')}, fault {st['fault']}", flush=True)


build_target = os.path.join(tmp, "build-target")
build = subprocess.Popen(
    ["bash", "-c", f"while true; do cargo build --release -q --workspace --target-dir {build_target} "
                   f">/dev/null 2>&1; rm -rf {build_target}; done"],
    cwd=ROOT, start_new_session=True)
failed = None
try:
    t_end = time.monotonic() + idle_s
    worst = 0.0
    while time.monotonic() < t_end:
        time.sleep(min(10.0, max(0.0, t_end - time.monotonic())))
        st = status()
        worst = max(worst, st["loop"]["longest_stall_ms"])
        if st["fault"] is not None:
            failed = f"fault while idle: {st['fault']}"
            break
    report(f"after {idle_s:.0f} s idle beside a build", status())
    if failed is None:
        cli = [CLI, "--addr", addr]
        subprocess.run(cli + ["servo", "on"], check=True, capture_output=True, timeout=30)
        t0 = time.monotonic()
        r = subprocess.run(cli + ["train", "--seconds", str(train_s)], capture_output=True,
                           text=True, timeout=train_s * 4 + 120)
        print(f"train --seconds {train_s:.0f}: exit {r.returncode} after {time.monotonic() - t0:.0f} s wall; "
              f"{(r.stdout + r.stderr).strip().splitlines()[-1:]}", flush=True)
        st = status()
        report("after training beside a build", st)
        if r.returncode != 0:
            failed = f"train exited {r.returncode}: {r.stderr.strip()}"
        elif st["fault"] is not None:
            failed = f"fault after training: {st['fault']}"
        elif not st["trained"]:
            failed = "training finished but the stage is not trained"
finally:
    os.killpg(build.pid, signal.SIGKILL)
    daemon.send_signal(signal.SIGTERM)
    try:
        daemon.wait(20)
    except subprocess.TimeoutExpired:
        daemon.kill()
    shutil.rmtree(tmp, ignore_errors=True)
if failed:
    print("SOAK FAILED:", failed)
    sys.exit(1)
stalls = [l.strip() for l in log if "stall" in l]
print(f"daemon log: {len(stalls)} stall lines; last: {stalls[-3:]}")
print("soak passed: no fault, training completed")
