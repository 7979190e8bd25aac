"""POV-Ray 3.7 as a peer: a Brass scene written as POV-Ray SDL, rendered, timed.

    python -m benchmarks.peers.povray SCENE.json -o OUT.png [--threads 2]

prints the timings as JSON.  POV-Ray is an optional benchmark extra
(``bash benchmarks/peers/install.sh``), never a dependency of Brass.

How a Brass scene (``shared/spec/scene.md``) maps onto POV-Ray:

* Handedness: Brass is right-handed, POV-Ray left-handed.  Every position and
  direction has its z negated; the camera's right then stays on the right
  (the mirror and the change of handedness cancel), so the images match
  pixel for pixel rather than mirrored.
* Camera: ``angle`` is POV-Ray's *horizontal* field of view, so it gets
  ``2 atan(tan(fov_y / 2) · width / height)``, with ``right x*aspect`` and
  ``up y`` and the scene's up as ``sky``.  One ray through each pixel centre
  (antialiasing off, ``-A``), as Brass at 1 spp.
* Light: a ``light_source`` is a point light with no distance falloff, as in
  the classic model; directional lights are ``parallel`` lights from far
  away.  With ``shadows`` off every object is ``no_shadow`` (a
  ``shadowless`` light would be the obvious choice, but POV-Ray's shadowless
  lights make no highlights).
* Material: POV-Ray multiplies ambient and diffuse by the pigment, so the
  pigment is K_d with ``diffuse 1`` and ``ambient`` is the colour K_a / K_d
  (``global_settings { ambient_light }`` is I_a); the highlight is ``phong``
  with ``phong_size`` = shininess, the same (R·V)^n lobe.  POV-Ray's
  ``phong`` amount is one number and the highlight takes the light's colour,
  so a coloured K_s cannot be given: the mean of its channels is used (brass
  K_s = (0.99, 0.94, 0.81) becomes a white 0.91).  This is the one known
  difference in shading; it does not change the amount of work.
* Reflection: ``reflection k_r`` and ``max_trace_level`` = max_depth + 1.
* Output: ``File_Gamma=1.0`` with ``assumed_gamma 1.0``: linear values, no
  gamma curve, as Brass's 8-bit output.

The tracing time is POV-Ray's own "Trace Time" from the render statistics it
prints on stderr; the whole-process time is measured around the subprocess.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from kernels.scene import DirectionalLight, Mesh, Plane, Scene, Sphere, Triangle, parse_scene
from kernels.scene_arrays import apply_transform, normal_transform

POVRAY = "povray"


def available() -> bool:
    """True if the ``povray`` binary is on PATH."""
    return shutil.which(POVRAY) is not None


def version() -> str:
    """POV-Ray's version line, e.g. ``POV-Ray 3.7.0.10.unofficial``."""
    proc = subprocess.run([POVRAY, "--version"], capture_output=True, text=True)
    for line in (proc.stdout + proc.stderr).splitlines():
        if line.startswith("POV-Ray "):
            return line.strip()
    return "POV-Ray (version unknown)"


def _v(p) -> str:
    """A Brass point or direction as a POV-Ray vector (z negated)."""
    x, y, z = (float(c) for c in p)
    return f"<{x:.9g}, {y:.9g}, {-z:.9g}>"


def _rgb(c) -> str:
    return "rgb <" + ", ".join(f"{float(x):.9g}" for x in c) + ">"


def _texture(m) -> str:
    kd = np.maximum(np.asarray(m.diffuse, dtype=np.float64), 1e-6)  # K_a / K_d stays finite
    ka = np.asarray(m.ambient, dtype=np.float64) / kd
    phong = float(np.mean(m.specular))
    refl = f" reflection {m.reflectivity:.9g}" if m.reflectivity > 0 else ""
    return (
        f"texture {{ pigment {{ {_rgb(kd)} }} finish {{ ambient {_rgb(ka)} diffuse 1 "
        f"brilliance 1 phong {phong:.9g} phong_size {m.shininess:.9g} specular 0{refl} }} }}"
    )


def scene_to_pov(scene: Scene) -> str:
    """POV-Ray 3.7 SDL for ``scene``."""
    cam = scene.camera
    aspect = cam.width / cam.height
    h_fov = math.degrees(2 * math.atan(math.tan(math.radians(cam.fov_y) / 2) * aspect))
    out = [
        "#version 3.7;",
        "global_settings { assumed_gamma 1.0 "
        f"ambient_light {_rgb(scene.ambient_light)} max_trace_level {scene.render.max_depth + 1} }}",
        f"background {{ {_rgb(scene.background)} }}",
        f"camera {{ perspective location {_v(cam.position)} sky {_v(cam.up)} up y "
        f"right x*{aspect:.9g} angle {h_fov:.9g} look_at {_v(cam.look_at)} }}",
    ]
    no_shadow = "" if scene.render.shadows else " no_shadow"
    centre = np.mean([getattr(o, "center", (0.0, 0.0, 0.0)) for o in scene.objects], axis=0)
    for light in scene.lights:
        colour = _rgb([c * light.intensity for c in light.color])
        if isinstance(light, DirectionalLight):
            d = np.asarray(light.direction, dtype=np.float64)
            d /= np.linalg.norm(d)
            far = centre - 1e5 * d
            out.append(
                f"light_source {{ {_v(far)} color {colour} parallel point_at {_v(centre)} }}"
            )
        else:
            out.append(f"light_source {{ {_v(light.position)} color {colour} }}")

    names: dict[str, str] = {}
    for obj in scene.objects:
        if obj.material not in names:
            names[obj.material] = f"M{len(names)}"
            out.append(f"#declare {names[obj.material]} = {_texture(scene.material(obj.material))}")
    for obj in scene.objects:
        tex = f"texture {{ {names[obj.material]} }}{no_shadow}"
        if isinstance(obj, Sphere):
            out.append(f"sphere {{ {_v(obj.center)}, {obj.radius:.9g} {tex} }}")
        elif isinstance(obj, Plane):
            n = np.asarray(obj.normal, dtype=np.float64)
            n /= np.linalg.norm(n)
            offset = float(np.dot(n, obj.point))
            out.append(f"plane {{ {_v(n)}, {offset:.9g} {tex} }}")
        else:
            assert isinstance(obj, (Mesh, Triangle))
            faces = obj.triangles() if isinstance(obj, Mesh) else [obj.vertices]
            tris = " ".join(f"triangle {{ {_v(a)}, {_v(b)}, {_v(c)} }}" for a, b, c in faces)
            out.append(f"mesh {{ {tris} {tex} }}")
    return "\n".join(out) + "\n"


@dataclass
class PovTiming:
    wall_seconds: float  # the whole povray process
    trace_seconds: float  # POV-Ray's "Trace Time"
    parse_seconds: float
    bounding_seconds: float
    threads: int


_TIME = r"{}:\s+\d+ hours?\s+\d+ minutes?\s+\d+ seconds? \(([\d.]+) seconds\)"


def _stat(name: str, text: str) -> float:
    m = re.search(_TIME.format(name), text)
    if m is None:
        raise RuntimeError(f"POV-Ray printed no {name!r}:\n{text[-2000:]}")
    return float(m.group(1))


def render(
    scene: Scene, output: str | Path | None = None, *, threads: int = 2, sdl: str | None = None
) -> PovTiming:
    """Render ``scene`` with POV-Ray (its SDL ``sdl`` if given: benchmarks/meshes.py's
    ``mesh2``); write the PNG to ``output`` if given."""
    with tempfile.TemporaryDirectory(prefix="brass-pov-") as tmp:
        # POV-Ray's I/O restrictions allow the working directory: work there
        Path(tmp, "scene.pov").write_text(scene_to_pov(scene) if sdl is None else sdl)
        cam = scene.camera
        cmd = [
            POVRAY, "scene.pov", f"+W{cam.width}", f"+H{cam.height}", "-D", "-A", "+Q9",
            f"+WT{threads}", "+FN8", "+Oout.png", "File_Gamma=1.0", "Display_Gamma=1.0",
            "-P", "-V", "+GS", "+GR",
        ]  # fmt: skip
        t = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            raise RuntimeError(f"povray exited {proc.returncode}:\n{proc.stderr[-2000:]}")
        text = proc.stderr + proc.stdout
        timing = PovTiming(
            wall_seconds=wall,
            trace_seconds=_stat("Trace Time", text),
            parse_seconds=_stat("Parse Time", text),
            bounding_seconds=_stat("Bounding Time", text),
            threads=threads,
        )
        if output is not None:
            shutil.copyfile(Path(tmp, "out.png"), output)
    return timing


# -- meshes (benchmarks/meshes.py) ---------------------------------------------------


def _rows(fmt: str, a: np.ndarray) -> str:
    return ",\n".join(fmt.format(*r) for r in a.tolist())


def _mesh2(mesh, texture: str) -> str:
    """One mesh as POV-Ray's ``mesh2``: shared vertices (z negated), vertex normals if smooth."""
    flip = np.array([1, 1, -1])
    arr = mesh.arrays
    faces = arr.kept_faces()
    text = [
        f"mesh2 {{ vertex_vectors {{ {len(arr.vertices)},\n",
        _rows("<{:.8g},{:.8g},{:.8g}>", apply_transform(mesh.transform, arr.vertices) * flip),
    ]
    if arr.normals is not None:
        n = normal_transform(mesh.transform, arr.normals) * flip
        text += [f"\n}} normal_vectors {{ {len(n)},\n", _rows("<{:.8g},{:.8g},{:.8g}>", n)]
    text += [f"\n}} face_indices {{ {len(faces)},\n", _rows("<{},{},{}>", faces),
             f"\n}} {texture} }}\n"]  # fmt: skip
    return "".join(text)


def mesh2_sdl(scene) -> str:
    """POV-Ray SDL for a scene of world meshes, each a ``mesh2`` (as scene_to_pov maps the rest)."""
    with warnings.catch_warnings():  # the header's centre of no objects is only for suns
        warnings.simplefilter("ignore", RuntimeWarning)
        parts = [scene_to_pov(scene.model_copy(update={"objects": []}))]
    shadow = "" if scene.render.shadows else " no_shadow"
    for i, mesh in enumerate(scene.objects):
        parts.append(f"#declare T{i} = {_texture(scene.material(mesh.material))}\n")
        parts.append(_mesh2(mesh, f"texture {{ T{i} }}{shadow}"))
    return "".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="a Brass scene document (JSON)")
    ap.add_argument("-o", "--output", help="write POV-Ray's PNG here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sdl", action="store_true", help="print the POV-Ray scene and stop")
    args = ap.parse_args(argv)
    scene = parse_scene(Path(args.scene).read_bytes())
    if args.sdl:
        print(scene_to_pov(scene), end="")
        return 0
    print(json.dumps(asdict(render(scene, args.output, threads=args.threads))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
