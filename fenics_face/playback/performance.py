r"""Captured performances in: weight files read into the keyframe tracks of the player.

``read_weights_file`` reads three CSV layouts, told apart by the header:

``frame,<name>,...``
    Keyframes at integer playback frames (``fenics_face.playback.player.load_weights_csv``,
    unchanged: weights outside [0, 1] are an error). Unless every column drives a target
    by the rule below, the tracks are returned as they are (a column that names no target
    stays ``weight_matrix``'s "unknown target" error).
``time_s,<name>,...``
    Samples at times in seconds of the playback (t = 0 is frame 1, times >= 0).
``Timecode,BlendShapeCount,<ARKit name>,...`` (Live Link Face)
    One row per captured frame; ``Timecode`` is ``HH:MM:SS:FF`` or ``HH:MM:SS:FF.fff``:
    hours, minutes, seconds, the frame number FF at the capture rate (``capture_fps``,
    default 60: the file does not say it) and an optional sub-frame fraction .fff of a
    frame, so t = 3600 HH + 60 MM + SS + (FF + 0.fff) / capture_fps. The first row is
    frame 1 of the playback. ``BlendShapeCount`` and the head and eye rotation columns
    (``HEAD_EYE_COLUMNS``, radians, not weights) are ignored without a warning.

Samples in seconds (``time_s``, Live Link) are resampled linearly onto the playback's
frames 1, 2, ... at ``fps`` (frame f at t = (f - 1) / fps, up to the last sample); a
value outside [0, 1] is clipped, with one warning per column naming it and how many
values were clipped.

Which column drives which target (one rule for every layout). A column is a *channel* of
its own name and, if it is an ARKit name, of the ICT FaceKit shapes ``ARKIT_TO_ICT`` maps it
to (``MouthSmileLeft`` -> ``mouthSmile_L``; ``BrowInnerUp`` and ``CheekPuff`` drive both
halves). Each target of the result has a *composition*, the source shapes it is the sum of
(``compositions``: the scene's ``[playback.shapes]`` or its ``[targets]`` list, e.g.
``jawOpen_mouthClose = ["jawOpen", "mouthClose"]``; a target without one is the one shape of
its own name). Per row of the file (keyframe or sample) the channels' weights s on the
shapes become target weights w by non-negative least squares,

    w = argmin_{w >= 0} |sum_i w_i a_i - s|,    a_i = the indicator of target i's shapes,

over the shapes of the compositions (a shape without a channel counts 0), solved by
``scipy.optimize.nnls`` on each group of targets that share shapes (a group of one target
is its closed form: the mean of its shapes' weights, w = sum_{s in A} s / |A|). So a sum
of shapes played at w is the capture wherever the capture is such a sum: jawOpen 0.8 and
mouthClose 0.5 give jawOpen 0.3 and jawOpen_mouthClose 0.5; mouthLowerDown_L = _R = 0.4
give mouthLowerDown = [L, R] 0.4; and Smile = [mouthSmile_L, mouthSmile_R] takes the mean
of the halves (their difference, a lopsided smile the rig has no shape for, is left out
silently). A row that needs a negative target weight (mouthClose without jawOpen: ICT's
corrective does not work alone) is played as the nearest non-negative sum, and one
warning names the targets, how many rows and the largest shortfall. The rows' target
weights are then resampled (linear, so wherever the capture is a sum of the targets the
resampled weights reproduce the resampled capture exactly).

A column that names a target and is no shape of any composition is that target's weight
itself (a target column, as in a ``frame`` file of target names), outside the rule. A
target none of whose shapes has a channel gets no track (it stays at 0). Columns that
drive no target are listed in one warning and ignored. Warnings go to ``warn`` (default
``warnings.warn`` with ``PerformanceWarning``). Bad input (a missing time column, an empty
file, a cell that is not a number, times that do not increase, a file that drives no
target) is an ``InputError`` naming the file, and the line and column where there is one.
"""
from __future__ import annotations

import csv
import math
import re
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph

from ..errors import InputError
from .player import load_weights_csv

#: Live Link Face's capture rate (fps) when the caller does not give one.
DEFAULT_CAPTURE_FPS = 60.0
#: A row whose non-negative fit leaves more residual than the unconstrained least squares by
#: over this (a weight, dimensionless) needs a negative target weight: warned (module docstring).
UNREACHABLE_TOLERANCE = 1e-9

#: The 52 ARKit blendshape names as Live Link Face writes its columns (PascalCase).
ARKIT_NAMES = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
    "EyeSquintLeft", "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight",
    "EyeLookOutRight", "EyeLookUpRight", "EyeSquintRight", "EyeWideRight", "JawForward",
    "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthRight",
    "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight",
    "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft",
    "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft",
    "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft",
    "NoseSneerRight", "TongueOut",
)
#: Live Link Face's head and eye rotation columns (radians): not weights, ignored.
HEAD_EYE_COLUMNS = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
                    "RightEyeYaw", "RightEyePitch", "RightEyeRoll")
#: ICT FaceKit's expression shapes (FaceXModel/<name>.obj), camelCase with _L/_R halves.
ICT_SHAPES = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
    "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R",
    "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R",
    "mouthFrown_L", "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L",
    "mouthLowerDown_R", "mouthPress_L", "mouthPress_R", "mouthPucker", "mouthRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmile_L",
    "mouthSmile_R", "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R",
    "noseSneer_L", "noseSneer_R",
)
#: ARKit name -> the ICT FaceKit shapes it drives (the same weight on each); () = ICT has none.
ARKIT_TO_ICT: dict[str, tuple[str, ...]] = {
    "EyeBlinkLeft": ("eyeBlink_L",), "EyeLookDownLeft": ("eyeLookDown_L",),
    "EyeLookInLeft": ("eyeLookIn_L",), "EyeLookOutLeft": ("eyeLookOut_L",),
    "EyeLookUpLeft": ("eyeLookUp_L",), "EyeSquintLeft": ("eyeSquint_L",), "EyeWideLeft": ("eyeWide_L",),
    "EyeBlinkRight": ("eyeBlink_R",), "EyeLookDownRight": ("eyeLookDown_R",),
    "EyeLookInRight": ("eyeLookIn_R",), "EyeLookOutRight": ("eyeLookOut_R",),
    "EyeLookUpRight": ("eyeLookUp_R",), "EyeSquintRight": ("eyeSquint_R",), "EyeWideRight": ("eyeWide_R",),
    "JawForward": ("jawForward",), "JawRight": ("jawRight",), "JawLeft": ("jawLeft",),
    "JawOpen": ("jawOpen",), "MouthClose": ("mouthClose",), "MouthFunnel": ("mouthFunnel",),
    "MouthPucker": ("mouthPucker",), "MouthRight": ("mouthRight",), "MouthLeft": ("mouthLeft",),
    "MouthSmileLeft": ("mouthSmile_L",), "MouthSmileRight": ("mouthSmile_R",),
    "MouthFrownLeft": ("mouthFrown_L",), "MouthFrownRight": ("mouthFrown_R",),
    "MouthDimpleLeft": ("mouthDimple_L",), "MouthDimpleRight": ("mouthDimple_R",),
    "MouthStretchLeft": ("mouthStretch_L",), "MouthStretchRight": ("mouthStretch_R",),
    "MouthRollLower": ("mouthRollLower",), "MouthRollUpper": ("mouthRollUpper",),
    "MouthShrugLower": ("mouthShrugLower",), "MouthShrugUpper": ("mouthShrugUpper",),
    "MouthPressLeft": ("mouthPress_L",), "MouthPressRight": ("mouthPress_R",),
    "MouthLowerDownLeft": ("mouthLowerDown_L",), "MouthLowerDownRight": ("mouthLowerDown_R",),
    "MouthUpperUpLeft": ("mouthUpperUp_L",), "MouthUpperUpRight": ("mouthUpperUp_R",),
    "BrowDownLeft": ("browDown_L",), "BrowDownRight": ("browDown_R",),
    "BrowInnerUp": ("browInnerUp_L", "browInnerUp_R"),
    "BrowOuterUpLeft": ("browOuterUp_L",), "BrowOuterUpRight": ("browOuterUp_R",),
    "CheekPuff": ("cheekPuff_L", "cheekPuff_R"),
    "CheekSquintLeft": ("cheekSquint_L",), "CheekSquintRight": ("cheekSquint_R",),
    "NoseSneerLeft": ("noseSneer_L",), "NoseSneerRight": ("noseSneer_R",),
    "TongueOut": (),
}

_TIMECODE = re.compile(r"^(\d+):(\d{1,2}):(\d{1,2}):(\d+)(?:\.(\d+))?$")
Tracks = dict[str, list[tuple[float, float]]]


class PerformanceWarning(UserWarning):
    """A weight file's column that is ignored or clipped."""


def parse_timecode(text: str, capture_fps: float = DEFAULT_CAPTURE_FPS) -> float:
    """Seconds of a Live Link Face timecode ``HH:MM:SS:FF[.fff]`` (FF frames at ``capture_fps``).

    Parameters
    ----------
    text : str
        The timecode; ``.fff`` is a fraction of a frame.
    capture_fps : float
        The capture rate (frames per second) the FF field counts.

    Returns
    -------
    float
        3600 HH + 60 MM + SS + (FF + 0.fff) / capture_fps, in s.

    Raises
    ------
    ValueError
        Not a timecode, or a field out of range (minutes, seconds >= 60; FF >= capture_fps).
    """
    m = _TIMECODE.match(text.strip())
    if m is None:
        raise ValueError(f"{text!r} is not a timecode HH:MM:SS:FF[.fff]")
    h, mi, s, ff = (int(g) for g in m.groups()[:4])
    frac = float("0." + m.group(5)) if m.group(5) else 0.0
    if mi >= 60 or s >= 60:
        raise ValueError(f"{text!r}: minutes and seconds must be < 60")
    if ff >= capture_fps:
        raise ValueError(f"{text!r}: frame {ff} is not below the capture rate {capture_fps:g} fps "
                         f"(give the capture rate)")
    return 3600.0 * h + 60.0 * mi + s + (ff + frac) / capture_fps


def read_weights_file(path, target_names: Iterable[str], *, fps: float,
                      compositions: Mapping[str, Iterable[str]] | None = None,
                      capture_fps: float = DEFAULT_CAPTURE_FPS,
                      warn: Callable[[str], None] | None = None) -> Tracks:
    """Keyframe tracks {target: [(frame, weight), ...]} from a weight or performance CSV.

    Parameters
    ----------
    path : path
        A ``frame``, ``time_s`` or Live Link Face CSV (module docstring).
    target_names : iterable of str
        The targets of the result.
    fps : float
        The playback's frame rate (frames per second), for the resampling.
    compositions : mapping, optional
        {target: [shape, ...]}: the source shapes each target is the sum of (the scene's
        ``[playback.shapes]`` and ``[targets]`` lists, ``play_scene.target_compositions``); a
        target not listed is the shape of its own name (module docstring).
    capture_fps : float
        The capture rate of a Live Link Face timecode's frame field.
    warn : callable, optional
        Receives each warning's text (default: ``warnings.warn`` with PerformanceWarning).

    Returns
    -------
    dict
        {target: [(frame, weight), ...]} for the targets the file drives; weights in [0, 1].

    Raises
    ------
    InputError
        The file is missing, empty or malformed, or drives none of the targets.
    """
    path = Path(path)
    names = [str(n) for n in target_names]
    warn = warn or (lambda text: warnings.warn(text, PerformanceWarning, stacklevel=3))
    if not path.is_file():
        raise InputError(path, "weight file not found")
    if _first_cell(path).lower() == "frame":       # today's keyframe reader, unchanged
        tracks = load_weights_csv(path)
        if all(n in names for n in tracks):
            return tracks
        frames = np.array([f for f, _ in next(iter(tracks.values()))])
        driven, unused = _drive({n: np.array([w for _, w in t]) for n, t in tracks.items()}, names, compositions,
                                path, warn)
        # strict, as before: a column that drives no target is weight_matrix's "unknown target"
        return tracks if unused or not driven else _keyframes(frames, driven)
    header, rows = _read_rows(path)
    kind = _detect_format(path, header)
    time_col = header.index("time_s" if kind == "time_s" else "Timecode")
    skip = {"BlendShapeCount", *HEAD_EYE_COLUMNS} if kind == "livelink" else set()
    value_cols = [i for i, c in enumerate(header) if i != time_col and c not in skip]
    times = _times(path, rows, time_col, kind, capture_fps)
    columns = {header[i]: _column(path, rows, i, header[i]) for i in value_cols}
    _clip(path, columns, warn)
    if kind == "livelink":
        times = times - times[0]
    driven, unused = _drive(columns, names, compositions, path, warn)
    if not driven:
        raise InputError(path, f"no column drives a target of the result (targets: {', '.join(names)}; "
                               f"columns: {', '.join(columns)})")
    if unused:
        warn(f"{path}: {len(unused)} column(s) drive no target and are ignored: {', '.join(unused)}")
    frames, driven = _resample(times, driven, fps)
    return _keyframes(frames, driven)


def _first_cell(path: Path) -> str:
    """The first cell of the first non-blank line ('' for an empty file)."""
    with open(path, newline="", encoding="utf-8") as fh:
        for cells in csv.reader(fh):
            if cells and any(c.strip() for c in cells):
                return cells[0].strip()
    return ""


def _read_rows(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """(header, [(line number, cells), ...]) without blank lines; InputError if empty."""
    rows = []
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        for cells in reader:
            if cells and any(c.strip() for c in cells):
                rows.append((reader.line_num, [c.strip() for c in cells]))
    if not rows:
        raise InputError(path, "the file is empty (no header, no rows)")
    header = rows[0][1]
    if len(rows) < 2:
        raise InputError(path, "the file has a header but no rows")
    for lineno, cells in rows[1:]:
        if len(cells) != len(header):
            raise InputError(path, f"line {lineno}: expected {len(header)} columns, got {len(cells)}")
    if len(set(header)) != len(header) or not all(header):
        raise InputError(path, f"column names in the header must be distinct and non-empty: {header}")
    return header, rows[1:]


def _detect_format(path: Path, header: list[str]) -> str:
    """'time_s' or 'livelink' from the header; InputError otherwise."""
    if header[0].lower() == "time_s":
        header[0] = "time_s"
        return "time_s"
    lower = [c.lower() for c in header]
    if "timecode" in lower:
        header[lower.index("timecode")] = "Timecode"
        if "blendshapecount" in lower:
            header[lower.index("blendshapecount")] = "BlendShapeCount"
        return "livelink"
    if "blendshapecount" in lower or any(c in ARKIT_NAMES for c in header):
        raise InputError(path, "a Live Link Face CSV needs a 'Timecode' column")
    raise InputError(path, "the first column must be 'frame' (integer frames) or 'time_s' (seconds), "
                           "or the file a Live Link Face CSV with a 'Timecode' column")


def _times(path: Path, rows, col: int, kind: str, capture_fps: float) -> np.ndarray:
    """Sample times (s) of the rows, checked finite, >= 0 (time_s) and increasing."""
    if not (math.isfinite(capture_fps) and capture_fps > 0):
        raise InputError("capture_fps", f"{capture_fps!r} must be > 0")
    times = []
    for lineno, cells in rows:
        text = cells[col]
        try:
            t = parse_timecode(text, capture_fps) if kind == "livelink" else float(text)
        except ValueError as exc:
            what = str(exc) if kind == "livelink" else f"{text!r} is not a number"
            raise InputError(path, f"line {lineno}, column {'Timecode' if kind == 'livelink' else 'time_s'}: "
                                   f"{what}") from None
        if not math.isfinite(t) or t < 0:
            raise InputError(path, f"line {lineno}, column time_s: {text!r} must be a finite time >= 0 s")
        if times and t <= times[-1]:
            raise InputError(path, f"line {lineno}: the time {text!r} does not increase "
                                   f"(times must increase strictly)")
        times.append(t)
    return np.array(times)


def _column(path: Path, rows, col: int, name: str) -> np.ndarray:
    """The values of one column; InputError naming the line and column of a non-number."""
    values = np.empty(len(rows))
    for k, (lineno, cells) in enumerate(rows):
        try:
            values[k] = float(cells[col])
        except ValueError:
            values[k] = math.nan
        if not math.isfinite(values[k]):
            raise InputError(path, f"line {lineno}, column {name!r}: {cells[col]!r} is not a number")
    return values


def _clip(path: Path, columns: dict[str, np.ndarray], warn) -> None:
    """Clip every column to [0, 1] in place, one warning per column that had to be."""
    for name, values in columns.items():
        outside = int(np.count_nonzero((values < 0.0) | (values > 1.0)))
        if outside:
            warn(f"{path}: column {name!r}: {outside} value(s) outside [0, 1] clipped")
            np.clip(values, 0.0, 1.0, out=values)


def _drive(columns: dict[str, np.ndarray], names: list[str], compositions, path, warn
           ) -> tuple[dict[str, np.ndarray], list[str]]:
    """({target: weights per row} by the rule of the module docstring, [columns that drive no target])."""
    channels, origin = {}, {}
    for col, values in columns.items():
        for ch in (col, *ARKIT_TO_ICT.get(col, ())):
            channels.setdefault(ch, values)
            origin.setdefault(ch, col)
    comp = {t: tuple(dict.fromkeys((compositions or {}).get(t, (t,)))) for t in names}
    shapes = {ch for c in comp.values() for ch in c}
    direct = [t for t in names if t in channels and t not in shapes]     # target columns
    driven = {t: channels[t] for t in direct}
    used = {origin[t] for t in direct}
    summed = [t for t in names if t not in driven and any(ch in channels for ch in comp[t])]
    for group in _sharing_groups(summed, comp):
        if len(group) == 1:                    # the closed form: the mean of the shapes' weights
            listed = comp[group[0]]
            driven[group[0]] = sum(channels[ch] for ch in listed if ch in channels) / len(listed)
        else:
            driven.update(_nonnegative_fit(group, comp, channels, path, warn))
        used.update(origin[ch] for t in group for ch in comp[t] if ch in channels)
    return {t: driven[t] for t in names if t in driven}, [c for c in columns if c not in used]


def _sharing_groups(targets: list[str], comp: dict[str, tuple[str, ...]]) -> list[list[str]]:
    """The targets split into groups connected by shared shapes (in the targets' order)."""
    if not targets:
        return []
    index = {t: k for k, t in enumerate(targets)}
    owners: dict[str, list[int]] = {}
    for t in targets:
        for ch in comp[t]:
            owners.setdefault(ch, []).append(index[t])
    rows = [k for ks in owners.values() for k in ks[1:]]
    cols = [ks[0] for ks in owners.values() for _ in ks[1:]]
    graph = scipy.sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(targets), len(targets)))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return [[t for t in targets if label[index[t]] == g] for g in dict.fromkeys(label)]


def _nonnegative_fit(group: list[str], comp, channels, path, warn) -> dict[str, np.ndarray]:
    """{target: weights per row} of a group of targets sharing shapes: per row the
    non-negative least-squares fit of their compositions to the shapes' weights (module
    docstring), with one warning when rows need a negative target weight."""
    shapes = list(dict.fromkeys(ch for t in group for ch in comp[t]))
    A = np.array([[1.0 if ch in comp[t] else 0.0 for t in group] for ch in shapes])
    rows = len(next(channels[ch] for ch in shapes if ch in channels))
    S = np.array([channels[ch] if ch in channels else np.zeros(rows) for ch in shapes]).T    # (rows, shapes)
    W = np.empty((rows, len(group)))
    shortfall = np.empty(rows)
    free = np.linalg.lstsq(A, S.T, rcond=None)[0].T                    # unconstrained least squares
    for k in range(rows):
        W[k], residual = scipy.optimize.nnls(A, S[k])
        shortfall[k] = residual - np.linalg.norm(A @ free[k] - S[k])
    bad = np.flatnonzero(shortfall > UNREACHABLE_TOLERANCE)
    if len(bad):
        worst = int(bad[np.argmax(shortfall[bad])])
        warn(f"{path}: {len(bad)} row(s) of the shapes {', '.join(shapes)} are no non-negative sum of the targets "
             f"{', '.join(group)} (a target would need a negative weight; worst: row {worst + 1}, "
             f"{shortfall[worst]:.3g} further off): played as the nearest non-negative sum")
    return {t: W[:, i] for i, t in enumerate(group)}


def _resample(times_s: np.ndarray, driven: dict[str, np.ndarray], fps: float):
    """(frames 1..N, {target: weights at those frames}): linear in time, frame f at (f - 1) / fps."""
    if not (math.isfinite(fps) and fps > 0):
        raise InputError("fps", f"{fps!r} must be > 0")
    num_frames = int(math.floor(times_s[-1] * fps + 1e-9)) + 1
    frames = np.arange(1, num_frames + 1, dtype=float)
    t = (frames - 1.0) / fps
    return frames, {n: np.interp(t, times_s, w) for n, w in driven.items()}


def _keyframes(frames: np.ndarray, driven: dict[str, np.ndarray]) -> Tracks:
    return {n: [(float(f), float(w)) for f, w in zip(frames, ws)] for n, ws in driven.items()}
