#!/usr/bin/env python3
"""Drive the pas stage from Python over the daemon's NDJSON protocol (docs/protocol.md).

Standard library only. Connects, reads the hello, switches the servo on, moves to a target
and waits until it is on target, then prints the result and the status.

    python3 examples/python/pas_client.py --addr 127.0.0.1:7700 --x-um 10 --y-um 5

Exit codes follow pas-cli: 0 success, 1 the daemon refused the command, 3 cannot connect.
"""

import argparse
import json
import socket
import sys


class DaemonError(Exception):
    """The daemon answered a request with ok: false."""

    def __init__(self, cmd, code, message):
        super().__init__(f"{cmd}: {code}: {message}")
        self.code = code


class PasClient:
    """A blocking client: one request at a time, events are collected on the side."""

    def __init__(self, host, port, timeout_s=10.0, token=None):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.file = self.sock.makefile("rw", encoding="utf-8", newline="\n")
        self.next_id = 1
        self.events = []
        self.hello = json.loads(self.file.readline())
        if self.hello.get("protocol") != "pas":
            raise RuntimeError(f"not a pas daemon: {self.hello}")
        if self.hello.get("auth_required"):
            if token is None:
                raise RuntimeError("the daemon requires a token (--token-file)")
            self.request("auth", token=token)

    def request(self, cmd, **params):
        """Sends one request and returns its result; raises DaemonError on refusal."""
        req_id = self.next_id
        self.next_id += 1
        self.file.write(json.dumps({"id": req_id, "cmd": cmd, **params}) + "\n")
        self.file.flush()
        while True:
            line = self.file.readline()
            if not line:
                raise ConnectionError("the daemon closed the connection")
            msg = json.loads(line)
            if "event" in msg:
                self.events.append(msg)
                continue
            if msg.get("id") != req_id:
                continue
            if msg["ok"]:
                return msg.get("result")
            err = msg.get("error", {})
            raise DaemonError(cmd, err.get("code"), err.get("message"))

    def close(self):
        self.file.close()
        self.sock.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--addr", default="127.0.0.1:7700", help="daemon HOST:PORT")
    ap.add_argument("--token-file", help="file with the daemon's token")
    ap.add_argument("--x-um", type=float, default=10.0, help="X target, µm")
    ap.add_argument("--y-um", type=float, default=5.0, help="Y target, µm")
    ap.add_argument("--tolerance-um", type=float, default=None,
                    help="on-target band, µm (default: the daemon's settle window, two "
                         "encoder counts)")
    ap.add_argument("--timeout-s", type=float, default=5.0, help="give up waiting after, s")
    args = ap.parse_args()

    host, _, port = args.addr.rpartition(":")
    token = None
    if args.token_file:
        with open(args.token_file, encoding="utf-8") as f:
            token = f.read().strip()
    try:
        client = PasClient(host.strip("[]"), int(port),
                           timeout_s=args.timeout_s + 10.0, token=token)
    except (OSError, RuntimeError, ValueError) as e:
        print(f"pas_client: cannot connect to {args.addr}: {e}", file=sys.stderr)
        return 3
    try:
        print(f"connected: daemon {client.hello['daemon_version']}, "
              f"workspace {client.hello['workspace']}")
        client.request("servo", on=True)
        moved = client.request("move", x_um=args.x_um, y_um=args.y_um, wait=True,
                               tolerance_um=args.tolerance_um, timeout_s=args.timeout_s)
        print(json.dumps(moved))
        status = client.request("status")
        print(f"position {status['position_um']} µm, mode {status['mode']}, "
              f"servo {'on' if status['servo'] else 'off'}, fault {status['fault']}")
        return 0 if moved["settled"] else 1
    except DaemonError as e:
        print(f"pas_client: daemon refused {e}", file=sys.stderr)
        return 1
    finally:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
