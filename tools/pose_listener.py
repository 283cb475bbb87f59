"""Listen to the live pose stream (OSC over UDP) and print it: the smallest possible client.

    python tools/pose_listener.py [--port 9000]      # then, elsewhere: make live

Prints at most ``--rate`` lines a second (every message is decoded and counted); Ctrl-C stops.
The message layout is documented in docs/pose_stream.md; any OSC library reads it as well.
"""

from __future__ import annotations

import argparse
import socket
import time

from hiball_graph.osc import decode_message


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=9000)
    ap.add_argument("--rate", type=float, default=5.0, help="lines per second (5)")
    args = ap.parse_args()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((args.host, args.port))
    print(f"listening on {args.host}:{args.port} (Ctrl-C to stop)", flush=True)
    n, gaps, last_print, last_seq = 0, 0, 0.0, None
    try:
        while True:
            address, a = decode_message(sock.recv(2048))
            if address == "/hiball/gap":
                gaps += 1
                print(f"gap: {a[2]} ({a[3]} readings lost) at t={a[0]:.4f} s", flush=True)
                continue
            if address != "/hiball/pose":
                continue
            n += 1
            seq, t, x, y, z, qw, qx, qy, qz = a[:9]
            missed = 0 if last_seq is None else seq - last_seq - 1
            last_seq = seq
            now = time.monotonic()
            if now - last_print >= 1.0 / args.rate:
                last_print = now
                sx, sy, sz = a[9:12]
                print(
                    f"#{seq:7d} t={t:9.4f} s  p=({x:+.4f}, {y:+.4f}, {z:+.4f}) m  "
                    f"q=({qw:+.4f}, {qx:+.4f}, {qy:+.4f}, {qz:+.4f})  "
                    f"sigma=({1e3 * sx:.2f}, {1e3 * sy:.2f}, {1e3 * sz:.2f}) mm  flags={a[-1]}"
                    + (f"  ({missed} missed)" if missed else ""),
                    flush=True,
                )
    except KeyboardInterrupt:
        print(f"\n{n} poses, {gaps} gap messages received")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
