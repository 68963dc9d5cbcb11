"""IES LM-63 photometric file parser: bytes → `Photometry`.

Layout (every version): an optional version line, header lines up to a line starting
``TILT=``, optional tilt data, then numbers only: the photometric record (10 numbers:
lamps, lumens per lamp, candela multiplier, vertical and horizontal angle counts,
photometric type, units type, width, length, height), the ballast record (3: ballast
factor, a version-dependent value, input watts), the vertical angles, the horizontal
angles and one row of candela values per horizontal angle.

- Versions: LM-63-1986 has no version line and its header is free text; "IESNA91"
  (1991), "IESNA:LM-63-1995", "IESNA:LM-63-2002" and "IES:LM-63-2019" open with one,
  and their header lines ``[KEY] value`` are collected, ``[MORE]`` continuing the
  previous key (repeated keys and continuations are joined with "\\n").
- Bytes are decoded as Latin-1 (files are ASCII or ISO-8859-1; every byte decodes, and a
  UTF-8 byte-order mark is dropped); CRLF, LF and CR line ends are accepted.
- After TILT= everything is a stream of numbers separated by blanks or commas, so
  records may wrap across lines anywhere (when a parse fails, a photometric or ballast
  record that does not fill its line is named as the likely cause).
- TILT=NONE: no tilt data. TILT=INCLUDE: lamp-to-luminaire geometry, number of pairs,
  angles, multiplying factors follow inline. TILT=<file>: the same four records in a
  separate file, resolved against the IES file's folder unless absolute (as ies2rad
  does; LM-63-2019 dropped this form, it is still accepted). How the factors apply:
  `Photometry.tilt_multiplier`.
- Candela values are multiplied by the candela multiplier and the ballast factor, and for
  LM-63-1986/1991 by the ballast-lamp photometric factor (the second ballast value). In
  1995 and 2002 that slot is "future use" and in 2019 it is the file-generation type,
  so it is not applied (as in Radiance's ies2rad).

Every problem raises `IesError` naming the file, the line and what was expected.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from andon.engine.models import INTENSITY_MAX
from andon.engine.photometry import (
    F64,
    FEET_TO_METRES,
    IesError,
    PhotometricType,
    Photometry,
    TiltData,
    angle_range_problem,
)

__all__ = ["IesError", "load_ies", "parse_ies"]

_VERSIONS = {  # version lines, upper case without blanks
    "IESNA:LM-63-1986": "LM-63-1986",
    "IESNA91": "LM-63-1991",
    "IESNA:LM-63-1991": "LM-63-1991",
    "IESNA:LM-63-1995": "LM-63-1995",
    "IESNA:LM-63-2002": "LM-63-2002",
    "IES:LM-63-2019": "LM-63-2019",
}
_VERSION_LIKE = re.compile(r"^IES(NA)?:LM-63-\d+$")
_TILT = re.compile(r"^\s*TILT\s*=(.*)$", re.IGNORECASE)
_KEYWORD = re.compile(r"^\s*\[([^\]]*)\](.*)$")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eEdD][+-]?\d+)?$")
_SEPARATORS = re.compile(r"[\s,]+")
_WS = " \t\r\n\f\v"
_TYPES: dict[int, PhotometricType] = {1: "C", 2: "B", 3: "A"}

_PHOTOMETRIC_FIELDS = (
    "number of lamps",
    "lumens per lamp",
    "candela multiplier",
    "number of vertical angles",
    "number of horizontal angles",
    "photometric type",
    "units type",
    "luminous opening width",
    "luminous opening length",
    "luminous opening height",
)
_BALLAST_FIELDS = ("ballast factor", "second ballast-line value", "input watts")


@dataclass
class _Numbers:
    """The numeric tokens after TILT=, each with its line number."""

    source: str
    tokens: list[str]
    lines: list[int]
    eof_line: int
    pos: int = 0

    @classmethod
    def from_lines(cls, source: str, lines: list[str], first_line: int) -> _Numbers:
        tokens: list[str] = []
        numbers: list[int] = []
        for k, text in enumerate(lines):
            for tok in _SEPARATORS.split(text.strip(_WS)):
                if tok:
                    tokens.append(tok)
                    numbers.append(first_line + k)
        last = numbers[-1] if numbers else first_line + max(len(lines) - 1, 0)
        return cls(source, tokens, numbers, last)

    def where(self, line: int) -> str:
        return f"{self.source} line {line}"

    def error(self, message: str, index: int | None = None) -> IesError:
        line = self.eof_line if index is None or index >= len(self.lines) else self.lines[index]
        return IesError(message, self.where(line), line)

    def take(self, n: int, what: str) -> F64:
        """The next n numbers; `what` names them in messages."""
        left = len(self.tokens) - self.pos
        if n > left:
            raise self.error(
                f"truncated file: expected {n} {what}, got {left} before the end of the file"
            )
        out = np.empty(n, dtype=np.float64)
        for k in range(n):
            tok = self.tokens[self.pos + k]
            if not _NUMBER.match(tok):
                raise self.error(f"expected a number ({what}), got {tok!r}", self.pos + k)
            out[k] = float(tok.replace("d", "e").replace("D", "e"))
        self.pos += n
        return out

    def take_one(self, what: str) -> tuple[float, str, int]:
        """The next number, its token as written and its index."""
        index = self.pos
        value = float(self.take(1, what)[0])
        return value, self.tokens[index], index

    def take_int(self, what: str, minimum: int) -> tuple[int, int]:
        value, tok, index = self.take_one(what)
        if value != math.floor(value):
            raise self.error(f"expected a whole number ({what}), got {tok!r}", index)
        if value < minimum:
            raise self.error(f"expected {what} of at least {minimum}, got {tok}", index)
        return int(value), index

    def on_line_of(self, index: int) -> int:
        """How many tokens share the line of token `index`."""
        return self.lines.count(self.lines[index])


def load_ies(
    path: str | os.PathLike[str], confine: str | os.PathLike[str] | None = None
) -> Photometry:
    """Read the IES LM-63 file at `path`; TILT=<file> resolves against its folder and, with
    `confine` (a scene bundle's folder), must lie inside that folder.

    Raises IesError (an InputError) if the file is missing, unreadable or malformed; its
    messages name the path as given.
    """
    p = Path(path)
    source = str(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise IesError("file not found", source) from None
    except IsADirectoryError:
        raise IesError("is a folder, not an IES file", source) from None
    except OSError as exc:
        raise IesError(f"cannot read the file: {exc.strerror or exc}", source) from None
    return parse_ies(data, source, p.parent, confine)


def parse_ies(
    data: bytes | str,
    source: str = "<string>",
    base_dir: str | os.PathLike[str] | None = None,
    confine: str | os.PathLike[str] | None = None,
) -> Photometry:
    """Parse IES LM-63 data.

    data: the file's bytes (decoded as Latin-1) or text.
    source: the name used in error messages and stored as `Photometry.source`.
    base_dir: folder against which TILT=<file> resolves; None refuses TILT=<file>.
    confine: a folder TILT=<file> must lie inside (a scene bundle's: an uploaded file must
    not read the server's other files), None for any.
    Raises IesError.
    """
    if isinstance(data, bytes):
        text = data.removeprefix(b"\xef\xbb\xbf").decode("latin-1")
    else:
        text = data.removeprefix("\ufeff")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if not text.strip(_WS):
        raise IesError("empty file: expected an IES LM-63 photometric file", source)

    found = next(((k, m) for k, line in enumerate(lines) if (m := _TILT.match(line))), None)
    if found is None:
        raise IesError(
            "no TILT= line: expected TILT=NONE, TILT=INCLUDE or TILT=<file> after the header "
            f"lines, got to the end of the file (line {len(lines)})",
            source,
        )
    tilt_index, tilt_match = found
    version, header = _read_header(lines[:tilt_index], source)
    keywords = _keywords(header) if version != "LM-63-1986" else {}

    tilt_line = tilt_index + 1
    spec = tilt_match.group(1).strip(_WS)
    if not spec:
        raise IesError(
            "TILT= names nothing: expected NONE, INCLUDE or a file name",
            f"{source} line {tilt_line}",
            tilt_line,
        )
    if spec.upper() in ("NONE", "INCLUDE"):
        spec = spec.upper()
    numbers = _Numbers.from_lines(source, lines[tilt_index + 1 :], tilt_line + 1)

    tilt: TiltData | None = None
    if spec == "INCLUDE":
        tilt = _read_tilt(numbers)
    elif spec != "NONE":
        tilt = _read_tilt_file(spec, base_dir, f"{source} line {tilt_line}", tilt_line, confine)

    photometric_at = numbers.pos
    ballast_at = photometric_at + len(_PHOTOMETRIC_FIELDS)
    common: dict[str, Any] = {
        "source": source,
        "version": version,
        "keywords": keywords,
        "header_lines": tuple(header),
        "tilt_spec": spec,
        "tilt": tilt,
    }
    try:
        return _read_photometry(numbers, common)
    except IesError as exc:
        raise _header_diagnosis(numbers, photometric_at, ballast_at, exc) from exc


def _read_header(lines: list[str], source: str) -> tuple[str, list[str]]:
    """(version, non-blank header lines after the version line)."""
    header = [line.strip(_WS) for line in lines if line.strip(_WS)]
    if not header:
        return "LM-63-1986", header
    first = re.sub(r"\s+", "", header[0].upper())
    if first in _VERSIONS:
        return _VERSIONS[first], header[1:]
    if _VERSION_LIKE.match(first):
        line = next(k for k, text in enumerate(lines, 1) if text.strip(_WS))
        raise IesError(
            f"unknown version line {header[0]!r}: expected IESNA91, IESNA:LM-63-1995, "
            "IESNA:LM-63-2002 or IES:LM-63-2019 (or no version line for LM-63-1986)",
            f"{source} line {line}",
            line,
        )
    return "LM-63-1986", header


def _keywords(header: list[str]) -> dict[str, str]:
    """[KEY] value lines: [MORE] continues the previous key; repeats are joined."""
    out: dict[str, str] = {}
    last: str | None = None
    for line in header:
        m = _KEYWORD.match(line)
        if m is None:
            continue
        key, value = m.group(1).strip(_WS).upper(), m.group(2).strip(_WS)
        if key == "MORE" and last is not None:
            out[last] += "\n" + value
            continue
        out[key] = f"{out[key]}\n{value}" if key in out else value
        last = key
    return out


def _read_tilt(numbers: _Numbers) -> TiltData:
    """The four tilt records: geometry, count, angles, factors."""
    geometry, at = numbers.take_int("lamp-to-luminaire geometry", 1)
    if geometry not in (1, 2, 3):
        raise numbers.error(f"lamp-to-luminaire geometry must be 1, 2 or 3, got {geometry}", at)
    count, _ = numbers.take_int("number of tilt angle and factor pairs", 1)
    start = numbers.pos
    angles = numbers.take(count, "tilt angles")
    bad = np.flatnonzero(np.diff(angles) <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        raise numbers.error(
            f"tilt angles must increase: {angles[k]:g} follows {angles[k - 1]:g}", start + k
        )
    start = numbers.pos
    factors = numbers.take(count, "tilt multiplying factors")
    bad = np.flatnonzero(factors < 0)
    if len(bad):
        raise numbers.error(
            f"tilt factors must be at least 0, got {factors[bad[0]]:g}", start + int(bad[0])
        )
    return TiltData(geometry, angles, factors)


def _read_tilt_file(
    spec: str,
    base_dir: str | os.PathLike[str] | None,
    where: str,
    line: int,
    confine: str | os.PathLike[str] | None = None,
) -> TiltData:
    """Tilt data from TILT=<spec>, relative to base_dir unless absolute (and inside
    `confine` when given)."""
    target = Path(spec)
    if confine is not None and (
        base_dir is None
        or target.is_absolute()
        or not (Path(base_dir) / target).resolve().is_relative_to(Path(confine).resolve())
    ):
        raise IesError(
            f"TILT={spec} names a file outside the scene bundle: expected a path "
            "relative to the IES file that stays inside the bundle",
            where,
            line,
        )
    if not target.is_absolute():
        if base_dir is None:
            raise IesError(
                f"TILT={spec} names a separate tilt file, which needs the IES file's folder "
                "to be found: load the file with load_ies(path) or pass base_dir",
                where,
                line,
            )
        target = Path(base_dir) / target
    try:
        data = target.read_bytes()
    except FileNotFoundError:
        raise IesError(f"TILT file {spec!r} not found (looked for {target})", where, line) from None
    except OSError as exc:
        raise IesError(f"cannot read TILT file {str(target)!r}: {exc}", where, line) from None
    lines = data.decode("latin-1").replace("\r\n", "\n").replace("\r", "\n").split("\n")
    numbers = _Numbers.from_lines(str(target), lines, 1)
    tilt = _read_tilt(numbers)
    if numbers.pos < len(numbers.tokens):
        raise numbers.error(
            f"unexpected {numbers.tokens[numbers.pos]!r} after the tilt factors: expected the "
            "end of the tilt file",
            numbers.pos,
        )
    return tilt


def _read_photometry(numbers: _Numbers, common: dict[str, Any]) -> Photometry:
    """Photometric and ballast records, angles and candela; `common` holds the fields read
    before them (source, version, keywords, header, tilt)."""
    version = common["version"]
    n_lamps, _ = numbers.take_int(_PHOTOMETRIC_FIELDS[0], 1)
    lumens, lumens_tok, at = numbers.take_one(_PHOTOMETRIC_FIELDS[1])
    if abs(lumens + 1.0) < 1e-9:
        lumens = -1.0
    elif lumens <= 0:
        raise numbers.error(
            f"lumens per lamp must be -1 (absolute photometry) or positive, got {lumens_tok}", at
        )
    multiplier, mult_tok, at = numbers.take_one(_PHOTOMETRIC_FIELDS[2])
    if multiplier <= 0:
        raise numbers.error(f"candela multiplier must be positive, got {mult_tok}", at)
    n_v, count_at = numbers.take_int(_PHOTOMETRIC_FIELDS[3], 2)
    n_h, _ = numbers.take_int(_PHOTOMETRIC_FIELDS[4], 1)
    code, at = numbers.take_int(_PHOTOMETRIC_FIELDS[5], 0)
    if code not in _TYPES:
        raise numbers.error(
            f"photometric type must be 1 (type C), 2 (type B) or 3 (type A), got {code}", at
        )
    units, at = numbers.take_int(_PHOTOMETRIC_FIELDS[6], 0)
    if units not in (1, 2):
        raise numbers.error(f"units type must be 1 (feet) or 2 (metres), got {units}", at)
    dims = numbers.take(3, "luminous opening width, length and height")
    ballast, ballast_tok, at = numbers.take_one(_BALLAST_FIELDS[0])
    if ballast <= 0:
        raise numbers.error(f"ballast factor must be positive, got {ballast_tok}", at)
    value2, value2_tok, _ = numbers.take_one(_BALLAST_FIELDS[1])
    watts, _, _ = numbers.take_one(_BALLAST_FIELDS[2])
    kind = _TYPES[code]

    count_line = numbers.lines[count_at]
    v_at = numbers.pos
    vertical = numbers.take(n_v, f"vertical angles (line {count_line} says {n_v})")
    h_at = numbers.pos
    horizontal = numbers.take(n_h, f"horizontal angles (line {count_line} says {n_h})")
    counts = f"line {count_line} gives {n_v} vertical and {n_h} horizontal angles"
    for name, angles, at in (("vertical", vertical, v_at), ("horizontal", horizontal, h_at)):
        bad = np.flatnonzero(np.diff(angles) <= 0)
        if len(bad):
            k = int(bad[0]) + 1
            raise numbers.error(
                f"{name} angles must increase: {angles[k]:g} follows {angles[k - 1]:g} "
                f"(angles {k} and {k + 1}; {counts})",
                at + k,
            )
    problem = angle_range_problem(kind, vertical, horizontal)
    if problem:
        at = v_at if problem.startswith(f"type {kind} vertical") else h_at
        raise numbers.error(f"{problem}; {counts}", at)

    c_at = numbers.pos
    raw = numbers.take(
        n_h * n_v, f"candela values ({n_h} horizontal x {n_v} vertical angles, line {count_line})"
    )
    bad = np.flatnonzero(raw < 0)
    if len(bad):
        k = int(bad[0])
        raise numbers.error(
            f"negative candela value {raw[k]:g} at horizontal angle {horizontal[k // n_v]:g} deg, "
            f"vertical angle {vertical[k % n_v]:g} deg: expected values of at least 0",
            c_at + k,
        )
    if numbers.pos < len(numbers.tokens):
        extra = len(numbers.tokens) - numbers.pos
        tok = numbers.tokens[numbers.pos]
        what = f"{extra} more numbers" if _NUMBER.match(tok) else f"unexpected text {tok!r}"
        raise numbers.error(
            f"{what} after the candela table: expected the file to end after {n_h} x {n_v} "
            f"candela values (check the angle counts on line {count_line})",
            numbers.pos,
        )
    scale_units = FEET_TO_METRES if units == 1 else 1.0
    applied = value2 if version in ("LM-63-1986", "LM-63-1991") else 1.0
    with np.errstate(over="ignore"):
        candela = raw.reshape(n_h, n_v) * (multiplier * ballast * applied)
    if not np.all(candela <= INTENSITY_MAX):  # NaN too: each factor parsed finite
        # far beyond any luminaire the engine's float32 overflows: frames would turn NaN
        raise numbers.error(
            f"candela values times the candela multiplier ({mult_tok}), ballast factor "
            f"({ballast:g}) and ballast-lamp factor ({applied:g}) reach "
            f"{float(np.nanmax(candela)):g} cd: expected at most {INTENSITY_MAX:g} cd",
            at,
        )
    return Photometry(
        photometric_type=kind,
        vertical_angles_deg=vertical,
        horizontal_angles_deg=horizontal,
        candela=candela,
        n_lamps=n_lamps,
        lumens_per_lamp=lumens,
        candela_multiplier=multiplier,
        ballast_factor=ballast,
        ballast_line_value2=value2,
        file_generation_type=value2_tok if version == "LM-63-2019" else None,
        input_watts=watts,
        units_type=units,
        width_m=float(dims[0]) * scale_units,
        length_m=float(dims[1]) * scale_units,
        height_m=float(dims[2]) * scale_units,
        **common,
    )


def _header_diagnosis(
    numbers: _Numbers, photometric_at: int, ballast_at: int, exc: IesError
) -> IesError:
    """When parsing failed, blame a photometric or ballast record whose first line does not
    hold exactly its numbers: a missing or extra number there shifts everything after."""
    for start, n, name in ((photometric_at, 10, "photometric"), (ballast_at, 3, "ballast")):
        if start >= len(numbers.tokens):
            break
        got = numbers.on_line_of(start)
        if got != n:
            line = numbers.lines[start]
            return IesError(
                f"expected {n} numbers on the {name} line, got {got} (then: {exc.message})",
                numbers.where(line),
                line,
            )
    return exc
