"""A heavy job on ``brass serve``: is it rendered once, and how soon does a cancel land?

The scene of the bug report (issue 9): 256×256, 100 samples a pixel, depth 16,
16 lights and 300 reflective spheres (seeded). Starts a real ``brass serve
--workers 2`` (SQLite in a temporary directory, the default 30 s lease and
automatic tiles) and measures:

1. the heavy job end to end: its status, attempts, the claims log, render_seconds;
2. a second heavy job cancelled ``--cancel-after`` seconds after it started running,
   with a tiny job submitted at the same moment on the one worker left busy: the
   time from the cancel to the tiny job finished bounds how long the cancelled
   render went on.

    python benchmarks/long_tiles.py              # a few minutes here
    python benchmarks/long_tiles.py --spp 36     # quicker
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.service_overhead import Server, scene  # noqa: E402


def many_mirrors(spp: int = 100, size: int = 256, spheres: int = 300, lights: int = 16) -> dict:
    """The bug report's scene: reflective spheres over a mirror floor, depth 16."""
    rng = random.Random(9)
    objects = [
        {
            "type": "sphere",
            "center": [rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(-6, 0)],
            "radius": rng.uniform(0.2, 0.6),
            "material": "chrome",
        }
        for _ in range(spheres)
    ]
    floor = {"type": "plane", "point": [0, -3.5, 0], "normal": [0, 1, 0], "material": "chrome"}
    return {
        "version": 1,
        "camera": {"position": [0, 0, 8], "look_at": [0, 0, -2], "width": size, "height": size},
        "lights": [
            {
                "type": "point",
                "position": [rng.uniform(-6, 6), 6, rng.uniform(-4, 6)],
                "intensity": 0.1,
            }
            for _ in range(lights)
        ],
        "objects": [*objects, floor],
        "render": {"samples_per_pixel": spp, "max_depth": 16, "shadows": True},
    }


def wait(server: Server, job_id: str, until=("succeeded", "failed", "cancelled")) -> dict:
    while (job := server.client.get(f"/v1/jobs/{job_id}").json())["status"] not in until:
        time.sleep(0.05)
    return job


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--spp", type=int, default=100, help="samples a pixel (a square)")
    parser.add_argument("--cancel-after", type=float, default=5.0)
    args = parser.parse_args()
    body = json.dumps(many_mirrors(args.spp)).encode()
    from jobs.store import JobStore

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        server = Server(data, workers=2, poll_seconds=0.1)
        try:
            t0 = time.perf_counter()
            job = wait(server, server.submit(body)["id"])
            took = time.perf_counter() - t0
            with JobStore(f"sqlite:///{data / 'brass.db'}", migrate=False) as store:
                claims = [(c.attempt, c.outcome) for c in store.claims(job["id"])]
            print(f"heavy job: {job['status']} in {took:.1f} s, attempts {job['attempts']}, "
                  f"claims {claims}, render_seconds {job['stats']['render_seconds']:.1f}")  # fmt: skip

            heavy = server.submit(body)["id"]
            wait(server, heavy, until=("running",))
            time.sleep(args.cancel_after)
            other = server.submit(body)["id"]  # keeps the second worker busy
            wait(server, other, until=("running",))
            t_cancel = time.perf_counter()
            server.client.delete(f"/v1/jobs/{heavy}").raise_for_status()
            tiny = server.submit(scene(32, 32))["id"]
            wait(server, tiny)
            print(f"cancel -> tiny job done on the freed worker: "
                  f"{time.perf_counter() - t_cancel:.2f} s")  # fmt: skip
            server.client.delete(f"/v1/jobs/{other}")
        finally:
            server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
