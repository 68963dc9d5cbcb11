"""The scene as Radiance input, in a folder a person can inspect and re-run by hand.

Everything goes through the Radiance binaries that the pyradiance wheel ships (its `bin/`
and `lib/` folders; no other Radiance install is used). `RadianceWriter` writes one folder:

- `materials.rad`: one diffuse `plastic` per scene material (`mat_<id>`, RGB = the material's
  reflectance, no specularity, no roughness: the paper treats every surface as diffuse);
- surface model and CG objects as `polygon`s, or as a Radiance `mesh` compiled by `obj2mesh`
  from a written OBJ when there are many triangles;
- area lights as `light` materials on their own meshes (front side emits, as Radiance does);
- the real-time lights of a lighting state (point, spot, emitter) as small `light` spheres
  of the light's radius, IES luminaires through Radiance's own `ies2rad` placed by `xform`;
- octrees by `oconv`, and `bake.sh` listing every command run, in order, with the
  environment it ran in.

No ambient term is ever used (`-av 0 0 0 -aw 0`): light comes from the light sources only.

Units and conversions (Radiance's own, `ray/src/common/color.h`):

- Radiance works in radiometric RGB: radiance in W/(sr·m²), irradiance in W/m² per channel.
  With its luminous efficacy of 179 lm/W, luminance (cd/m²) and illuminance (lux) are
  179 × (0.265 R + 0.670 G + 0.065 B) (`luminance`).
- A light of luminance L (cd/m²) and colour c is written with radiance c_k · L / 179 per
  channel: the colour multiplies each channel, as the colour of a real-time light does
  (DESIGN.md §1), so a lightmap channel is c_k times the illuminance of the white light.
- An area light given by its flux Φ (lm) emits from the front of its triangles as a
  Lambertian surface of luminance L = Φ / (π A), A the emitting area (m²).
- A point light of I cd and radius r becomes a sphere of radiance I / (π r² · 179): seen
  from outside, such a sphere has intensity π r² L = I in every direction.

Coordinates: Radiance gets world coordinates minus `origin` (a metre-rounded point near the
scene), so a scene far from the world origin keeps its precision in the text files.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from andon.engine.errors import InputError
from andon.engine.geometry import photometric_frame
from andon.engine.lighting import Emitter, PointLight, SpotLight
from andon.engine.scene import AreaLight, Material

# Radiance's luminous efficacy of its "white" (equal-energy) light, lm/W.
RADIANCE_EFFICACY = 179.0
# Radiance's luminance weights of its R, G, B primaries (CIE_rf, CIE_gf, CIE_bf in color.h,
# 0.265, 0.670, 0.065 to three places).
LUMINANCE_WEIGHTS = (0.265074126, 0.670114631, 0.064811243)

# Above this many triangles a part is written as an obj2mesh `mesh`, below as polygons.
MESH_THRESHOLD = 20000
# Default limit for one Radiance command other than rtrace/rpict (seconds).
TOOL_TIMEOUT = 600.0

GeometryMode = Literal["auto", "polygons", "mesh"]
RealTimeLight = PointLight | SpotLight | Emitter

F64 = NDArray[np.float64]

ANDON_CAL = """{ andon.cal: written by andon. Spot fall-off of andon's real-time spot lights
  (DESIGN.md §1): smoothstep in cos between the outer and the inner cone.
  A1 A2 A3: unit spot axis (world); A4: cos(outer angle); A5: cos(inner angle).
  A light source's pattern sees D pointing from the lit point to the source, so the
  direction of emission is -D. }
andon_cosa = -(Dx*A1 + Dy*A2 + Dz*A3);
andon_x = if(A5 - A4 - 1e-12, max(0, min(1, (andon_cosa - A4)/(A5 - A4))),
	if(andon_cosa - A4, 1, 0));
andon_spot = andon_x*andon_x*(3 - 2*andon_x);
"""


class RadianceError(InputError):
    """A Radiance program failed, was missing or ran past its time limit.

    `tool` names the program, `command` the full command line, `returncode` its exit
    status (None when it did not run to the end) and `stderr` what it printed there.
    """

    def __init__(
        self,
        tool: str,
        message: str,
        command: str = "",
        returncode: int | None = None,
        stderr: str = "",
    ) -> None:
        self.tool = tool
        self.command = command
        self.returncode = returncode
        self.stderr = stderr
        text = message
        if command:
            text += f"\n  command: {command}"
        if stderr.strip():
            tail = stderr.strip().splitlines()[-20:]
            text += "\n  stderr:\n    " + "\n    ".join(tail)
        super().__init__(text, tool)


# ------------------------------------------------------------------ binaries


def _package_dir() -> Path:
    spec = importlib.util.find_spec("pyradiance")
    if spec is None or not spec.submodule_search_locations:
        raise RadianceError("pyradiance", "the pyradiance package is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


def radiance_bin() -> Path:
    """The folder of the Radiance binaries shipped in the pyradiance wheel."""
    return _package_dir() / "bin"


def radiance_lib() -> Path:
    """The folder of Radiance's library files (`rayinit.cal`, `source.cal`, ...)."""
    return _package_dir() / "lib"


def radiance_tool(name: str) -> Path:
    """Full path of the Radiance program `name`; RadianceError if the wheel lacks it."""
    path = radiance_bin() / name
    if not path.is_file():
        raise RadianceError(name, f"Radiance program {name!r} not found in {radiance_bin()}")
    return path


def radiance_environment() -> dict[str, str]:
    """The environment Radiance programs run in: the wheel's `bin` first on PATH (for the
    `!xform` lines of scene files, which oconv runs through the shell) and RAYPATH = the
    working folder, then the wheel's `lib`."""
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(radiance_bin()), env.get("PATH", "")])
    env["RAYPATH"] = os.pathsep.join([".", str(radiance_lib())])
    return env


def run_radiance(
    args: Sequence[str | Path],
    *,
    cwd: Path,
    timeout: float = TOOL_TIMEOUT,
    stdin: Path | None = None,
    stdout: Path | None = None,
) -> tuple[bytes, str]:
    """Run a Radiance program (args[0] is its name) in `cwd`; returns its stdout (empty
    when written to the file `stdout`) and stderr. RadianceError with its stderr when it
    fails, is missing, runs longer than `timeout` seconds, or (oconv, xform) reports that
    a `!command` of a scene file failed."""
    name = str(args[0])
    argv = [str(radiance_tool(name)), *(str(a) for a in args[1:])]
    shown = shlex.join([name, *(str(a) for a in args[1:])])
    if stdin is not None:
        shown += f" < {stdin}"
    if stdout is not None:
        shown += f" > {stdout}"
    with contextlib.ExitStack() as files:
        fin = files.enter_context(open(cwd / stdin, "rb")) if stdin is not None else None
        fout = files.enter_context(open(cwd / stdout, "wb")) if stdout is not None else None
        try:
            proc = subprocess.run(
                argv,
                cwd=cwd,
                env=radiance_environment(),
                stdin=fin if fin is not None else subprocess.DEVNULL,
                stdout=fout if fout is not None else subprocess.PIPE,
                stderr=subprocess.PIPE,
                timeout=timeout,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            err = exc.stderr.decode(errors="replace") if exc.stderr else ""
            raise RadianceError(
                name, f"{name} ran longer than {timeout:g} s", shown, None, err
            ) from None
    err = proc.stderr.decode(errors="replace")
    if proc.returncode != 0:
        raise RadianceError(
            name, f"{name} failed (exit {proc.returncode})", shown, proc.returncode, err
        )
    if "bad status from" in err or "empty file" in err:
        raise RadianceError(name, f"{name}: a command in a scene file failed", shown, 0, err)
    return proc.stdout or b"", err


def stream_radiance(
    args: Sequence[str | Path],
    *,
    cwd: Path,
    stdin: Path,
    stdout: Path,
    expected_bytes: int,
    timeout: float,
    on_progress: Callable[[float], None] | None = None,
    poll: float = 0.2,
) -> str:
    """Run a long Radiance program (rtrace, rpict) from file `stdin` to file `stdout` in
    `cwd`, calling `on_progress(fraction)` as its output grows toward `expected_bytes`.

    The program runs in its own process group; on any exception here (Ctrl-C, and SIGTERM
    when called from the main thread, included) or past `timeout` seconds that group is
    terminated, the partial output removed, and the
    exception (or a RadianceError) raised. stderr goes to a temporary file, shown on failure
    and returned (its warnings) on success.
    """
    name = str(args[0])
    argv = [str(radiance_tool(name)), *(str(a) for a in args[1:])]
    shown = shlex.join([name, *(str(a) for a in args[1:])]) + f" < {stdin} > {stdout}"
    err_path = cwd / (stdout.name + ".stderr")
    started = time.monotonic()
    with (
        _terminate_as_exit(),
        open(cwd / stdin, "rb") as fin,
        open(cwd / stdout, "wb") as fout,
        open(err_path, "wb") as ferr,
    ):
        proc = subprocess.Popen(
            argv,
            cwd=cwd,
            env=radiance_environment(),
            stdin=fin,
            stdout=fout,
            stderr=ferr,
            start_new_session=True,
        )
        try:
            while True:
                try:
                    proc.wait(timeout=poll)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if on_progress is not None and expected_bytes > 0:
                    size = (cwd / stdout).stat().st_size
                    on_progress(min(1.0, size / expected_bytes))
                if time.monotonic() - started > timeout:
                    raise _TimedOut
        except BaseException as exc:
            _stop(proc)
            (cwd / stdout).unlink(missing_ok=True)
            err = err_path.read_text(errors="replace") if err_path.exists() else ""
            err_path.unlink(missing_ok=True)
            if isinstance(exc, _TimedOut):
                message = f"{name} ran longer than {timeout:g} s"
                raise RadianceError(name, message, shown, None, err) from None
            raise
    err = err_path.read_text(errors="replace")
    err_path.unlink(missing_ok=True)
    size = (cwd / stdout).stat().st_size
    if proc.returncode != 0 or size != expected_bytes:
        (cwd / stdout).unlink(missing_ok=True)
        what = (
            f"{name} failed (exit {proc.returncode})"
            if proc.returncode
            else f"{name} wrote {size} bytes, expected {expected_bytes}"
        )
        raise RadianceError(name, what, shown, proc.returncode, err)
    if on_progress is not None:
        on_progress(1.0)
    return err


@contextlib.contextmanager
def _terminate_as_exit() -> Iterator[None]:
    """While a Radiance program runs from the main thread, SIGTERM raises SystemExit, so
    that the program's process group is stopped too instead of being orphaned."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _exit(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _TimedOut(Exception):
    """Internal: a streamed program ran past its limit."""


def collapse_warnings(lines: Sequence[str], keep: int = 8) -> list[str]:
    """Radiance warnings without repeats: lines that differ only in a quoted object name
    are counted once ("... (×32)"), at most `keep` kinds listed."""
    kinds: dict[str, tuple[str, int]] = {}
    for line in lines:
        key = re.sub(r'"[^"]*"', '"…"', line.strip())
        first, count = kinds.get(key, (line.strip(), 0))
        kinds[key] = (first, count + 1)
    out = [f"{first} (×{count})" if count > 1 else first for first, count in kinds.values()]
    if len(out) > keep:
        out = [*out[:keep], f"... and {len(out) - keep} more kinds of warning"]
    return out


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Terminate a program started by `stream_radiance` and the processes it forked (its
    own process group, e.g. rtrace -n's workers), then reap it."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, 15)
    except (ProcessLookupError, PermissionError):
        proc.terminate()
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, 9)
        except (ProcessLookupError, PermissionError):
            proc.kill()
        proc.wait(timeout=5.0)


# ------------------------------------------------------------------ photometry


def luminance(rgb: ArrayLike) -> F64:
    """Radiance RGB (..., 3) → photometric value (...): radiance W/(sr·m²) → cd/m², or
    irradiance W/m² → lux, 179 × (0.265 R + 0.670 G + 0.065 B)."""
    return np.asarray(RADIANCE_EFFICACY * (np.asarray(rgb, dtype=np.float64) @ LUMINANCE_WEIGHTS))


def triangle_areas(vertices: ArrayLike, faces: ArrayLike) -> F64:
    """(m,) areas (m²) of triangles `faces` (m, 3) over `vertices` (n, 3) metres."""
    t = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def source_luminance(source: AreaLight, area: float) -> float:
    """Luminance (cd/m²) of an area light's emitting side: its `luminance`, or from its
    `flux` (lm) L = Φ / (π A) for a Lambertian emitter of area `area` (m²)."""
    if source.luminance is not None:
        return float(source.luminance)
    if area <= 0.0:
        raise InputError(f"expected an emitting area > 0 m², got {area:g}", source.mesh)
    assert source.flux is not None  # the model requires one of the two
    return float(source.flux) / (math.pi * area)


def emission_rgb(luminance_cd_m2: float, color: ArrayLike) -> tuple[float, float, float]:
    """Radiance `light` RGB (W/(sr·m²)) of luminance L (cd/m²) with colour multipliers c:
    c_k · L / 179 (the colour scales each channel, as for real-time lights)."""
    c = np.asarray(color, dtype=np.float64) * (luminance_cd_m2 / RADIANCE_EFFICACY)
    return (float(c[0]), float(c[1]), float(c[2]))


def euler_xyz(rotation: ArrayLike) -> tuple[float, float, float]:
    """Angles (degrees) a, b, c with rotation = Rz(c)·Ry(b)·Rx(a): the order of
    `xform -rx a -ry b -rz c`. Well defined at b = ±90° (a is then taken as 0)."""
    r = np.asarray(rotation, dtype=np.float64)
    s = -float(np.clip(r[2, 0], -1.0, 1.0))
    b = math.asin(s)
    if abs(s) < 1.0 - 1e-12:
        a = math.atan2(r[2, 1], r[2, 2])
        c = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: only a ∓ c is defined
        a = 0.0
        c = math.atan2(-r[0, 1], r[1, 1])
    return (math.degrees(a), math.degrees(b), math.degrees(c))


def ies_rotation(direction: ArrayLike, roll_deg: float) -> F64:
    """(3, 3) world-from-ies2rad rotation of an IES luminaire aimed along `direction`.

    ies2rad's luminaire has θ = 0 along its −Z and ψ = 0 along +X, ψ = 90° along +Y
    (source.cal); andon's photometric frame (`photometric_frame`) has θ = 0 along the
    light's direction, so local (x, y, −z) map to the frame's (x, y, z) columns.
    """
    basis = photometric_frame(direction, roll_deg)
    return np.column_stack([basis[:, 0], basis[:, 1], -basis[:, 2]])


def emitter_polygons(vertices: ArrayLike, faces: ArrayLike) -> list[list[int]]:
    """Triangles (m, 3) joined in pairs into planar convex quads where two share an edge
    with the same orientation and plane; the rest stay triangles. Vertex index lists,
    counter-clockwise seen from the front.

    Radiance samples a large `light` polygon by subdividing it; thin triangles subdivide
    badly ("triangular source with poor aspect", "aiming failure"), so emitters are written
    as the quads they were modelled from whenever the triangles allow it.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    scale = float(np.ptp(v, axis=0).max()) if len(v) else 1.0
    edges: dict[tuple[int, int], int] = {}
    for i, (a, b, c) in enumerate(f.tolist()):
        for u, w in ((a, b), (b, c), (c, a)):
            edges[(u, w)] = i
    used = np.zeros(len(f), dtype=bool)
    out: list[list[int]] = []
    for i, tri in enumerate(f.tolist()):
        if used[i]:
            continue
        used[i] = True
        merged = None
        for k in range(3):
            u, w, opp = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            j = edges.get((w, u))
            if j is None or used[j] or float(n[i] @ n[j]) < 1.0 - 1e-9:
                continue
            x = next(q for q in f[j].tolist() if q not in (u, w))
            if abs(float(n[i] @ (v[x] - v[u]))) > 1e-9 * scale:
                continue
            quad = [u, x, w, opp]
            p = v[quad]
            turns = [
                float(n[i] @ np.cross(p[(q + 1) % 4] - p[q], p[(q + 2) % 4] - p[(q + 1) % 4]))
                for q in range(4)
            ]
            if min(turns) > 0.0:
                merged = quad
                used[j] = True
                break
        out.append(merged if merged is not None else tri)
    return out


# ------------------------------------------------------------------ writer


def _fmt(values: NDArray[np.float64]) -> str:
    return " ".join(f"{v:.10g}" for v in values)


def _polygons(modifiers: Sequence[str], name: str, tri: F64) -> str:
    """Radiance polygons of triangles `tri` (m, 3, 3), local coordinates."""
    lines = []
    for i, (mod, t) in enumerate(zip(modifiers, tri, strict=True)):
        lines.append(f"{mod} polygon {name}.{i}\n0\n0\n9 {_fmt(t.ravel())}\n")
    return "".join(lines)


@dataclass
class RadianceWriter:
    """Writes Radiance input files into `folder` and records every command it runs.

    origin : (3,) float64 world point (metres) that is Radiance's (0, 0, 0); `local(p)`
        converts world points. `commands` are the shell lines (run in `folder`) that
        `write_script` puts into `bake.sh`.
    """

    folder: Path
    origin: F64 = field(default_factory=lambda: np.zeros(3))
    timeout: float = TOOL_TIMEOUT
    commands: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.origin = np.asarray(self.origin, dtype=np.float64)

    def local(self, points: ArrayLike) -> F64:
        """World points (..., 3) → Radiance coordinates."""
        return np.asarray(points, dtype=np.float64) - self.origin

    def note(self, comment: str) -> None:
        """A comment line in the script."""
        self.commands.append("# " + comment.replace("\n", " "))

    def run(
        self, args: Sequence[str | Path], stdin: str | None = None, stdout: str | None = None
    ) -> bytes:
        """Run a Radiance program in the folder and record the command."""
        line = shlex.join([str(a) for a in args])
        if stdin:
            line += f" < {shlex.quote(stdin)}"
        if stdout:
            line += f" > {shlex.quote(stdout)}"
        self.commands.append(line)
        out, err = run_radiance(
            args,
            cwd=self.folder,
            timeout=self.timeout,
            stdin=Path(stdin) if stdin else None,
            stdout=Path(stdout) if stdout else None,
        )
        self.warnings.extend(ln for ln in err.splitlines() if "warning" in ln)
        return out

    def write(self, name: str, text: str) -> str:
        """Write a text file into the folder; returns its name."""
        (self.folder / name).write_text(text)
        return name

    # -- materials and geometry ------------------------------------------------------------

    @staticmethod
    def material_name(material_id: str) -> str:
        return f"mat_{material_id}"

    def materials(self, materials: Sequence[Material], name: str = "materials.rad") -> str:
        """Diffuse `plastic` per material (RGB = reflectance, specularity 0, roughness 0)."""
        out = ["# andon materials: diffuse plastic, RGB = the material's reflectance\n"]
        for m in materials:
            r, g, b = m.reflectance
            out.append(
                f"void plastic {self.material_name(m.id)}\n0\n0\n5 {r:.6g} {g:.6g} {b:.6g} 0 0\n"
            )
        self.write("andon.cal", ANDON_CAL)
        return self.write(name, "".join(out))

    def triangles(
        self,
        name: str,
        vertices: ArrayLike,
        faces: ArrayLike,
        modifiers: Sequence[str],
        face_modifier: ArrayLike,
        mode: GeometryMode = "auto",
        materials_file: str = "materials.rad",
    ) -> str:
        """Triangles (world `vertices` (n, 3), `faces` (m, 3)) with modifier
        `modifiers[face_modifier[i]]` on face i, as polygons or an obj2mesh mesh; returns
        the .rad file name. `materials_file` defines the modifiers (obj2mesh needs it)."""
        v = self.local(vertices)
        f = np.asarray(faces, dtype=np.int64)
        fm = np.asarray(face_modifier, dtype=np.int64)
        use_mesh = mode == "mesh" or (mode == "auto" and len(f) > MESH_THRESHOLD)
        if not use_mesh:
            mods = [modifiers[k] for k in fm]
            text = f"# {name}: {len(f)} triangles, coordinates relative to {self.origin.tolist()}\n"
            return self.write(f"{name}.rad", text + _polygons(mods, name, v[f]))
        lines = [f"# {name}: {len(f)} triangles, relative to {self.origin.tolist()}\n"]
        lines.extend(f"v {_fmt(p)}\n" for p in v)
        for k in np.unique(fm):
            lines.append(f"usemtl {modifiers[int(k)]}\n")
            lines.extend(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f[fm == k])
        self.write(f"{name}.obj", "".join(lines))
        self.run(["obj2mesh", "-a", materials_file, f"{name}.obj", f"{name}.rtm"])
        return self.write(
            f"{name}.rad",
            f"# {name}: obj2mesh of {name}.obj\nvoid mesh {name}\n1 {name}.rtm\n0\n0\n",
        )

    def area_light(
        self,
        name: str,
        vertices: ArrayLike,
        faces: ArrayLike,
        rgb: tuple[float, float, float],
    ) -> list[str]:
        """An emitting mesh: `light` of radiance `rgb` W/(sr·m²) on each triangle's front
        (counter-clockwise) side, coplanar triangle pairs joined into quads
        (`emitter_polygons`); returns its file name in a list."""
        mat = f"{name}.light"
        v = self.local(vertices)
        polys = emitter_polygons(v, faces)
        out = [
            f"# area light {name}: luminance {float(luminance(rgb)):.6g} cd/m², "
            f"{len(polys)} polygons, coordinates relative to {self.origin.tolist()}\n"
        ]
        out.append(f"void light {mat}\n0\n0\n3 {rgb[0]:.8g} {rgb[1]:.8g} {rgb[2]:.8g}\n\n")
        for i, poly in enumerate(polys):
            out.append(f"{mat} polygon {name}.{i}\n0\n0\n{3 * len(poly)} {_fmt(v[poly].ravel())}\n")
        return [self.write(f"{name}.rad", "".join(out))]

    # -- real-time lights ------------------------------------------------------------------

    def realtime_light(
        self,
        name: str,
        light: RealTimeLight,
        scale: float = 1.0,
        ies_file: Path | None = None,
        max_candela: float | None = None,
    ) -> str:
        """A real-time light as a Radiance source: a sphere of the light's radius and
        intensity `scale` × I (cd), spot fall-off by `andon.cal`, IES distribution through
        ies2rad (`ies_file`, with `max_candela` the file's peak so that a given intensity
        rescales it as the engine does). Returns the .rad file name."""
        r = float(light.radius)
        centre = self.local(light.position)
        color = np.asarray(light.color, dtype=np.float64)
        spot = ""
        chain = "void"
        if isinstance(light, SpotLight):
            ax = np.asarray(light.direction, dtype=np.float64)
            co = math.cos(math.radians(light.outer_angle))
            ci = math.cos(math.radians(light.inner_angle))
            spot = (
                f"void brightfunc {name}.spot\n2 andon_spot andon.cal\n0\n"
                f"5 {_fmt(ax)} {co:.12g} {ci:.12g}\n\n"
            )
            chain = f"{name}.spot"
        if light.ies is None:
            intensity = scale * float(light.intensity or 0.0)
            rgb = color * intensity / (math.pi * r * r * RADIANCE_EFFICACY)
            text = (
                f"# {light.kind} light {light.id!r}: {intensity:.6g} cd, radius {r:g} m\n"
                + spot
                + f"{chain} light {name}.light\n0\n0\n3 {_fmt(rgb)}\n\n"
                + f"{name}.light sphere {name}.sphere\n0\n0\n4 {_fmt(centre)} {r:.10g}\n"
            )
            return self.write(f"{name}.rad", text)
        if ies_file is None:
            raise InputError(
                f"light {light.id!r} names IES file {light.ies!r}: give its path", "ies"
            )
        multiplier = scale
        if light.intensity is not None:
            if not max_candela or max_candela <= 0:
                multiplier = 0.0
            else:
                multiplier = scale * float(light.intensity) / max_candela
        base = f"{name}.ies"
        shutil.copyfile(ies_file, self.folder / f"{base}.src.ies")
        self.run(
            [
                "ies2rad",
                "-dm",
                "-i",
                f"{r:.10g}",
                "-c",
                *(f"{c:.8g}" for c in color),
                "-m",
                f"{multiplier:.10g}",
                "-o",
                base,
                f"{base}.src.ies",
            ]
        )
        rad = (self.folder / f"{base}.rad").read_text()
        if spot:  # put the spot fall-off under ies2rad's distribution in the modifier chain
            rad, n = re.subn(
                r"^'void' brightdata", f"'{chain}' brightdata", rad, count=1, flags=re.M
            )
            if n != 1:
                raise RadianceError("ies2rad", f"unexpected ies2rad output in {base}.rad")
            (self.folder / f"{base}.rad").write_text(rad)
        a, b, c = euler_xyz(ies_rotation(light.direction, light.roll))
        text = (
            f"# {light.kind} light {light.id!r} with IES {light.ies}, × {multiplier:.6g}\n"
            + spot
            + f"!xform -rx {a:.12g} -ry {b:.12g} -rz {c:.12g} -t {_fmt(centre)} {base}.rad\n"
        )
        return self.write(f"{name}.rad", text)

    # -- octrees and the script ------------------------------------------------------------

    def octree(self, name: str, files: Sequence[str]) -> str:
        """`oconv files > name.oct`; returns the octree's file name."""
        out = f"{name}.oct"
        self.run(["oconv", *files], stdout=out)
        return out

    def write_script(self, readme: str, name: str = "bake.sh") -> Path:
        """Write `bake.sh` (every recorded command, in order, with Radiance's environment)
        and README.md (`readme`) into the folder."""
        lines = [
            "#!/bin/sh",
            "# Written by andon: the Radiance commands it ran, in order. Re-run by hand with",
            "#   sh bake.sh",
            "# RADIANCE_BIN / RADIANCE_LIB default to the pyradiance wheel andon used.",
            "set -e",
            'cd "$(dirname "$0")"',
            f': "${{RADIANCE_BIN:={radiance_bin()}}}"',
            f': "${{RADIANCE_LIB:={radiance_lib()}}}"',
            'PATH="$RADIANCE_BIN:$PATH"; RAYPATH=".:$RADIANCE_LIB"; export PATH RAYPATH',
            "",
            *self.commands,
            "",
        ]
        path = self.folder / name
        path.write_text("\n".join(lines))
        path.chmod(0o755)
        (self.folder / "README.md").write_text(readme)
        return path


def local_origin(points: ArrayLike) -> F64:
    """Radiance origin for a scene: (0, 0, 0) unless the scene's bounding-box centre lies
    more than 1 km from the world origin, then that centre rounded to metres."""
    p = np.asarray(points, dtype=np.float64)
    centre = 0.5 * (p.min(axis=0) + p.max(axis=0))
    return np.round(centre) if float(np.abs(centre).max()) > 1000.0 else np.zeros(3)
