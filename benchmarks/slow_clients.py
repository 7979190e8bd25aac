"""Slow clients against a real ``brass serve``: how long they hold connections.

Starts ``brass serve --workers 0`` (default limits unless given: header timeout
10 s, body timeout 60 s, 512 connections) on a temporary data directory, opens
``--clients`` connections that each send a request's first bytes and then one
more byte every 0.5 s, and prints how many were refused at once (503), how many
were closed by a deadline, how long the last one lasted, and whether a normal
request still got through meanwhile.

    python benchmarks/slow_clients.py                      # 1000 header tricklers
    python benchmarks/slow_clients.py --body --clients 300 # body tricklers
    python benchmarks/slow_clients.py --env BRASS_HEADER_TIMEOUT_SECONDS=3
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import socket
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.serving import serving  # noqa: E402

HEADERS = b"GET /v1/jobs HTTP/1.1\r\nHost: localhost\r\nX-Slow: "
BODY = (
    b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
    b"Content-Length: 1000000\r\n\r\n{"
)


def trickle(
    port: int,
    clients: int,
    prefix: bytes,
    *,
    seconds: float,
    interval: float = 0.5,
    during=None,
) -> list[tuple[float | None, bytes]]:
    """Open ``clients`` connections to 127.0.0.1:``port``, send ``prefix`` on each, then
    one more byte every ``interval`` s, for at most ``seconds``. Each connection's
    (seconds until the server closed it, or None; what the server answered on it).
    ``during()``, if given, is called once, a second in."""
    socks = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(clients)]
    for s in socks:
        s.sendall(prefix)
        s.setblocking(False)
    start = time.monotonic()
    closed: dict[int, float] = {}
    answers = [b""] * clients
    while len(closed) < clients and time.monotonic() - start < seconds:
        for i, s in enumerate(socks):
            if i in closed:
                continue
            try:
                data = s.recv(65536)
                answers[i] += data
                if not data:
                    closed[i] = time.monotonic() - start
                    continue
            except BlockingIOError:
                pass
            except OSError:
                closed[i] = time.monotonic() - start
                continue
            with contextlib.suppress(OSError):
                s.send(b" ")
        if during is not None and time.monotonic() - start > 1:
            during()
            during = None
        time.sleep(interval)
    for s in socks:
        s.close()
    return [(closed.get(i), answers[i]) for i in range(clients)]


def _run(port: int, clients: int, prefix: bytes, limit: float) -> dict:
    probe = []

    def get_jobs():
        t = time.monotonic()
        with contextlib.suppress(httpx.HTTPError):
            code = httpx.get(f"http://127.0.0.1:{port}/v1/jobs", timeout=5).status_code
            probe.append((code, round(time.monotonic() - t, 2)))

    result = trickle(port, clients, prefix, seconds=limit, during=get_jobs)
    times = [t for t, _ in result if t is not None]
    return {
        "refused": sum(answer.startswith(b"HTTP/1.1 503") for _, answer in result),
        "closed": len(times),
        "open_at_end": clients - len(times),
        "last_closed_s": round(max(times), 1) if times else None,
        "probe": probe[0] if probe else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=1000)
    parser.add_argument("--body", action="store_true", help="trickle the body, not the headers")
    parser.add_argument("--limit", type=float, default=120.0, help="give up after (s)")
    parser.add_argument("--env", action="append", default=[], help="NAME=VALUE for the server")
    args = parser.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, args.clients + 256)), hard))
    env = dict(e.split("=", 1) for e in args.env)
    with tempfile.TemporaryDirectory() as tmp, serving(tmp, env={**os.environ, **env}) as server:
        result = _run(server.port, args.clients, BODY if args.body else HEADERS, args.limit)
    kind = "body" if args.body else "header"
    print(f"{args.clients} {kind} tricklers, server env {env or 'defaults'}:")
    for key, value in result.items():
        print(f"  {key}: {value}")


if __name__ == "__main__":
    main()
