"""A job's latency: where the time goes, the codecs, a warm worker, a fresh host.

Sections (each printed as a markdown table; results in docs/benchmarks.md, "Latency"):

1. ``codecs``: size and encode time of the EXR compressions and PNG zlib levels and
   filters, on the 1080p seed, 100 spheres and seeded noise (the worst case).
2. ``store``: the image path in this process for the 1080p seed: the path before
   (EXR zip written and fsynced, then decoded and encoded as PNG at level 6 with
   libpng's filters on the first fetch) against ``FileImageStore.put`` with the job's
   format.
3. ``warm``: a real ``python -m service serve`` (SQLite in a temporary directory,
   uvicorn on 127.0.0.1, one worker): POST → PNG bytes of the 1080p seed, ``--jobs``
   jobs one after another, median and p95, with a breakdown from the job's times;
   with ``--baseline DIR`` (a ``git archive`` of another commit) its server too, the
   two alternating job by job.
4. ``fresh``: the first job after a ``brass worker`` starts on a host whose PoCL cache
   is empty (a fresh ``POCL_CACHE_DIR``), without and with the binary that another
   worker stored in the job store, prewarm off (the binary's effect alone) and on.
5. ``cli``: ``brass render`` against POV-Ray's whole process, from
   ``benchmarks/latency_cli.py`` when that module exists.

    python -m benchmarks.latency                 # everything (a few minutes here)
    python -m benchmarks.latency --only codecs,store
    python -m benchmarks.latency --jobs 20 --quick
    git archive main | tar -x -C /tmp/main-copy   # a baseline to alternate with
    python -m benchmarks.latency --only warm --baseline /tmp/main-copy
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import service_overhead  # noqa: E402
from benchmarks.service_overhead import Server, _time, p95  # noqa: E402

SECTIONS = ("codecs", "store", "warm", "fresh", "cli")


def best(fn, repeat: int = 3) -> tuple[float, object]:
    """The fastest of ``repeat`` calls (seconds) and the last result: the machine is
    shared, so the minimum is the least disturbed run."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def table(header: tuple[str, ...], rows: list[tuple]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def images() -> dict:
    import numpy as np

    from benchmarks.scenes import brass_sphere, many_spheres
    from kernels.render import render

    seed = render(brass_sphere()).image
    return {
        "seed": seed,
        "100 spheres": render(many_spheres(100)).image,
        "noise": np.random.default_rng(0).random(seed.shape, dtype=np.float32),
    }


def _encode(path: str, pixels, attributes: dict, plugin: str, kind: str) -> None:
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, kind)
    for name, value in attributes.items():
        spec.attribute(name, value)
    out = oiio.ImageOutput.create(plugin)
    if not (out.open(path, spec) and out.write_image(pixels) and out.close()):
        raise RuntimeError(oiio.geterror())


def _quantize_whole(image):
    """``quantize`` as it was: one float64 copy of the whole image."""
    import numpy as np

    v = np.clip(image.astype(np.float64), 0.0, 1.0) * 255.0
    return np.nan_to_num(np.floor(v + 0.5), nan=0.0).astype(np.uint8)


def codecs(tmp: Path, quick: bool) -> str:
    from kernels.image import quantize

    rows = []
    for name, image in images().items():
        for comp in ("none", "rle", "zip", "zips", "piz", "dwaa"):
            path = str(tmp / f"c-{comp}.exr")
            attrs = {"compression": comp}
            t, _ = best(lambda p=path, i=image, a=attrs: _encode(p, i, a, "openexr", "float"))
            rows.append((name, f"EXR {comp}", f"{os.path.getsize(path) / 1e6:.2f}",
                         f"{t * 1e3:.0f}"))  # fmt: skip
        t_whole, _ = best(lambda i=image: _quantize_whole(i))
        t_bands, pixels = best(lambda i=image: quantize(i))
        rows.append(
            (name, "quantize: the whole array in float64 (before)", "", f"{t_whole * 1e3:.0f}")
        )
        rows.append(
            (name, "quantize: in bands (kernels.image.quantize)", "", f"{t_bands * 1e3:.0f}")
        )
        for level, filt in ((6, None), (1, 8), (3, 8), (6, 8), (9, None)):
            attrs = {"png:compressionLevel": level} | ({} if filt is None else {"png:filter": filt})
            path = str(tmp / "c.png")
            t, _ = best(lambda p=path, q=pixels, a=attrs: _encode(p, q, a, "png", "uint8"))
            label = f"PNG level {level}, {'no filter' if filt else 'adaptive filters'}"
            rows.append((name, label, f"{os.path.getsize(path) / 1e6:.3f}", f"{t * 1e3:.0f}"))
        if quick:
            break
    return table(("image (1920×1080)", "codec", "MB", "encode ms (best of 3)"), rows)


def store(tmp: Path, quick: bool) -> str:
    """The image path of one 1080p seed job in this process, before and now."""
    from benchmarks.scenes import brass_sphere
    from jobs.images import FileImageStore
    from kernels.files import atomic_write
    from kernels.image import quantize, read_image
    from kernels.render import render

    image = render(brass_sphere()).image
    n = iter(range(1, 10**6))

    def before() -> tuple[float, float]:
        path = tmp / f"before-{next(n)}.exr"
        t0 = time.perf_counter()
        atomic_write(path, lambda p: _encode(p, image, {"compression": "zip"}, "openexr",
                                             "float"), once=True)  # fmt: skip
        t1 = time.perf_counter()
        pixels, _ = read_image(path)
        _encode(str(path.with_suffix(".png")), quantize(pixels), {}, "png", "uint8")
        return t1 - t0, time.perf_counter() - t1

    files = FileImageStore(tmp / "now")

    def now() -> tuple[float, float]:
        t0 = time.perf_counter()
        key = files.put(f"{next(n):032x}", 1, image, {"Software": "brass"}, formats=("png",))
        t1 = time.perf_counter()
        files.get_bytes(key, "png")
        return t1 - t0, time.perf_counter() - t1

    rows = []
    for name, fn in (("before: EXR zip + fsync, PNG made on first fetch", before),
                     ("now: put(formats=png): EXR rle + PNG, one fsync pass", now)):  # fmt: skip
        runs = [fn() for _ in range(3 if quick else 7)]
        put_ms = statistics.median(r[0] for r in runs) * 1e3
        fetch_ms = statistics.median(r[1] for r in runs) * 1e3
        rows.append((name, f"{put_ms:.0f}", f"{fetch_ms:.0f}", f"{put_ms + fetch_ms:.0f}"))
    return table(("1080p seed, median", "store ms", "first fetch ms", "sum ms"), rows)


def seed_body(width: int = 1920, height: int = 1080) -> bytes:
    doc = json.loads((REPO / "examples" / "brass-sphere.json").read_text())
    doc["camera"].update(width=width, height=height)
    return json.dumps(doc).encode()


def _breakdown(job: dict) -> dict:
    stats = job["stats"]
    created, started, finished = (_time(job[k]) for k in ("created_at", "started_at",
                                                          "finished_at"))  # fmt: skip
    return {
        "queue → claimed": started - created,
        "render": stats["render_seconds"],
        "store image": stats.get("store_seconds", 0.0),
        "rest of the worker": finished
        - started
        - stats["render_seconds"]
        - stats.get("store_seconds", 0.0),
    }


@contextlib.contextmanager
def _serving(repo: Path | None, data_dir: Path):
    """A ``Server`` (benchmarks.service_overhead) run from ``repo`` (a copy of another
    commit, for a baseline in the same run), or from this checkout."""
    saved = service_overhead.REPO
    service_overhead.REPO = repo or saved
    try:
        server = Server(data_dir, 1, 0.1)
    finally:
        service_overhead.REPO = saved
    try:
        yield server
    finally:
        server.close()


def _one_job(server: Server, body: bytes, client_poll: float) -> tuple[float, dict]:
    t0 = time.perf_counter()
    job = server.wait(server.submit(body), client_poll)
    t1 = time.perf_counter()
    server.image(job)
    t2 = time.perf_counter()
    return t2 - t0, {**_breakdown(job), "GET image": t2 - t1}


def warm(tmp: Path, jobs: int, client_poll: float, baseline: Path | None) -> str:
    """``jobs`` jobs one after another on this checkout's server and, with
    ``baseline``, on that one's too, alternating job by job."""
    body = seed_body()
    names = ["this checkout"] + ([f"baseline {baseline.name}"] if baseline else [])
    with contextlib.ExitStack() as stack:
        servers = [stack.enter_context(_serving(None, tmp / "warm"))]
        if baseline:
            servers.append(stack.enter_context(_serving(baseline, tmp / "warm-base")))
        for server in servers:  # warm-up: the build of this variant, first connections
            for _ in range(3):
                server.round_trip(body, client_poll)
        results: list[list] = [[] for _ in servers]
        for _ in range(jobs):
            for server, out in zip(servers, results, strict=True):
                out.append(_one_job(server, body, client_poll))
    header = ["1080p seed, warm worker"]
    for name in names:
        header += [f"{name}: median ms", "p95 ms"]
    rows = []
    for part in ["POST → PNG bytes", *results[0][0][1]]:
        row = [part]
        for out in results:
            values = [t if part == "POST → PNG bytes" else p[part] for t, p in out]
            row += [f"{statistics.median(values) * 1e3:.1f}", f"{p95(values) * 1e3:.1f}"]
        rows.append(tuple(row))
    return f"{jobs} jobs each, 1 worker each, client poll {client_poll * 1e3:g} ms\n\n" + table(
        tuple(header), rows
    )


def _worker(server: Server, data_dir: Path, pocl: Path, **settings) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    env |= {"POCL_CACHE_DIR": str(pocl), "BRASS_LOG_LEVEL": "WARNING", "BRASS_POLL_SECONDS": "0.1"}
    env |= {f"BRASS_{k.upper()}": str(v) for k, v in settings.items()}
    database = f"sqlite:///{(data_dir / 'brass.db').resolve()}"
    log = open(data_dir.parent / "worker.log", "ab")  # noqa: SIM115 - the process keeps it
    return subprocess.Popen(
        [sys.executable, "-m", "service", "worker", "--database", database, "--data-dir",
         str(data_dir)], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip


def _first_job(server: Server, data_dir: Path, pocl: Path, body: bytes, **settings) -> tuple:
    """Start a worker, wait until it is registered (and its prewarm done, if any), then
    time one job: POST → PNG bytes; the job's stats."""
    proc = _worker(server, data_dir, pocl, **settings)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            workers = [w for w in server.client.get("/v1/workers").json()["workers"]
                       if w["state"] == "active" and w["pid"] == proc.pid]  # fmt: skip
            if workers and (not settings.get("prewarm_variants")
                            or (workers[0]["prewarm"] or {}).get("state") == "done"):  # fmt: skip
                break
            time.sleep(0.05)
        else:
            raise SystemExit("the worker did not start")
        total, job = server.round_trip(body, 0.002)
        return total, job["stats"], workers[0].get("prewarm")
    finally:
        proc.terminate()
        proc.wait(60)


def fresh(tmp: Path, width: int, height: int) -> str:
    body = seed_body(width, height)
    data_dir = tmp / "fresh"
    server = Server(data_dir, 0, 0.1)
    rows = []
    try:
        cases = [
            ("never built anywhere, no shared binaries", {"max_program_binary_bytes": 0}),
            ("never built anywhere: builds and stores it", {}),
            ("built by another host: from the store", {}),
            ("built by another host, prewarm on", {"prewarm_variants": 4}),
        ]
        for i, (name, settings) in enumerate(cases):
            settings = {"prewarm_variants": 0} | settings
            total, stats, prewarm = _first_job(server, data_dir, tmp / f"pocl-{i}", body,
                                               **settings)  # fmt: skip
            rows.append((name, f"{total * 1e3:.0f}", f"{stats['render_seconds'] * 1e3:.0f}",
                         f"{stats['build_seconds'] * 1e3:.0f}", stats["program"],
                         f"{prewarm['seconds']:.2f} s" if prewarm else "off"))  # fmt: skip
    finally:
        server.close()
    return table((f"first job, {width}×{height} seed, empty PoCL cache", "POST → PNG ms",
                  "render ms", "of which program + packing ms", "program", "prewarm"), rows)  # fmt: skip


def cli(quick: bool) -> str:
    try:
        from benchmarks import latency_cli
    except ImportError:
        print("benchmarks/latency_cli.py is not here: the brass render section is skipped")
        return "(skipped: no benchmarks/latency_cli.py)"
    return latency_cli.run(quick)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", default=",".join(SECTIONS), help="comma-separated sections")
    parser.add_argument("--jobs", type=int, default=50, help="jobs on the warm worker")
    parser.add_argument("--client-poll", type=float, default=0.002, help="seconds")
    parser.add_argument("--quick", action="store_true", help="fewer images and repeats")
    parser.add_argument(
        "--baseline",
        type=Path,
        help="a copy of another commit (git archive) to alternate with in the warm section",
    )
    args = parser.parse_args()
    only = args.only.split(",")
    with tempfile.TemporaryDirectory(prefix="brass-latency-") as tmp:
        tmp = Path(tmp)
        for section in only:
            t0 = time.perf_counter()
            if section == "codecs":
                out = codecs(tmp, args.quick)
            elif section == "store":
                out = store(tmp, args.quick)
            elif section == "warm":
                out = warm(tmp, args.jobs, args.client_poll, args.baseline)
            elif section == "fresh":
                out = fresh(tmp, 1920, 1080)
            elif section == "cli":
                out = cli(args.quick)
            else:
                raise SystemExit(f"--only: unknown section {section!r}; known: {SECTIONS}")
            print(f"\n### {section} ({time.perf_counter() - t0:.0f} s)\n\n{out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
