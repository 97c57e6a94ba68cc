"""Write the shipped performances in Live Link Face's CSV layout (60 fps).

smile_frown_livelink.csv (3 s, for meshes/ict_mouth.toml): a smile (MouthSmileLeft/Right)
rises over 0.25-0.75 s, holds and falls by 1.35 s; a frown (MouthFrownLeft/Right) rises over
1.5-2.0 s, holds and falls by 2.7 s; the face rests to 3 s. Around them: two blinks, a
little jaw and cheek motion with the smile, the brows with the frown, and a slow head sway
(radians).

mouth_rig_livelink.csv (4 s, for meshes/ict_rig.toml): the mouth through the rig's shapes in
overlapping phrases: a lopsided smile (0.2-1.0 s), a funnel with the upper lip shrugged
(0.8-1.6 s), the jaw and mouth to the left (1.4-2.3 s), the lips parted by the upper-lip
raisers and lower-lip depressors (2.1-3.0 s), a frown with the lower lip shrugged and rolled
in (2.8-3.7 s), rest to 4 s; blinks, brows and a head sway that the rig does not have.

Every blendshape value lies in [0, 1].
Deterministic (no random numbers): run ``.venv/bin/python meshes/performances/make_performance.py``.
"""
from __future__ import annotations

import math
from pathlib import Path

from fenics_face.playback.performance import ARKIT_NAMES, HEAD_EYE_COLUMNS

CAPTURE_FPS = 60
SECONDS = 3.0
START = (10, 20, 30)            # the timecode of the first row: 10:20:30:00 (a time of day)
HERE = Path(__file__).resolve().parent

ARKIT = ARKIT_NAMES           # the columns, in Live Link Face's order (fenics_face.playback.performance)
HEAD_EYE = HEAD_EYE_COLUMNS


def smooth(t: float, a: float, b: float) -> float:
    """0 before a, 1 after b, a smoothstep between."""
    x = min(1.0, max(0.0, (t - a) / (b - a)))
    return x * x * (3.0 - 2.0 * x)


def pulse(t: float, rise: tuple[float, float], fall: tuple[float, float]) -> float:
    """Rises over ``rise``, holds at 1, falls over ``fall`` (s)."""
    return smooth(t, *rise) * (1.0 - smooth(t, *fall))


def pose(t: float) -> dict[str, float]:
    """The weights (and head/eye rotations, rad) at time t (s)."""
    smile = pulse(t, (0.25, 0.75), (1.05, 1.35))
    frown = pulse(t, (1.5, 2.0), (2.3, 2.7))
    blink = max(pulse(t, (0.10, 0.15), (0.15, 0.22)), pulse(t, (1.40, 1.45), (1.45, 1.52)))
    w = dict.fromkeys(ARKIT, 0.0)
    w["MouthSmileLeft"], w["MouthSmileRight"] = smile, 0.96 * smile     # a slightly lopsided smile
    w["MouthFrownLeft"], w["MouthFrownRight"] = 0.95 * frown, frown
    w["EyeBlinkLeft"] = w["EyeBlinkRight"] = blink
    w["CheekSquintLeft"] = w["CheekSquintRight"] = 0.4 * smile
    w["EyeSquintLeft"] = w["EyeSquintRight"] = 0.3 * smile
    w["JawOpen"] = 0.05 + 0.1 * smile
    w["BrowDownLeft"] = w["BrowDownRight"] = 0.5 * frown
    w["BrowInnerUp"] = 0.3 * frown
    w["MouthShrugLower"] = 0.4 * frown
    w["CheekPuff"] = 0.02
    rot = dict.fromkeys(HEAD_EYE, 0.0)
    rot["HeadYaw"] = 0.05 * math.sin(2.0 * math.pi * t / SECONDS)
    rot["HeadPitch"] = -0.03 * math.sin(math.pi * t / SECONDS)
    rot["LeftEyeYaw"] = rot["RightEyeYaw"] = 0.1 * math.sin(4.0 * math.pi * t / SECONDS)
    return w | rot


def phrase(t: float, start: float, end: float) -> float:
    """A phrase that rises over its first 40 %, holds and falls over its last 40 % (s)."""
    span = 0.4 * (end - start)
    return pulse(t, (start, start + span), (end - span, end))


def rig_pose(t: float) -> dict[str, float]:
    """mouth_rig_livelink.csv's weights (and head/eye rotations, rad) at time t (s)."""
    smile = phrase(t, 0.2, 1.0)
    funnel = phrase(t, 0.8, 1.6)
    left = phrase(t, 1.4, 2.3)
    part = phrase(t, 2.1, 3.0)
    frown = phrase(t, 2.8, 3.7)
    blink = max(pulse(t, (0.05, 0.10), (0.10, 0.17)), pulse(t, (2.45, 2.50), (2.50, 2.57)))
    w = dict.fromkeys(ARKIT, 0.0)
    w["MouthSmileLeft"], w["MouthSmileRight"] = smile, 0.85 * smile
    w["CheekSquintLeft"], w["CheekSquintRight"] = 0.5 * smile, 0.4 * smile
    w["MouthFunnel"] = 0.8 * funnel
    w["MouthShrugUpper"] = 0.3 * funnel
    w["JawLeft"] = 0.7 * left
    w["MouthLeft"] = 0.5 * left
    w["MouthUpperUpLeft"], w["MouthUpperUpRight"] = 0.6 * part, 0.7 * part
    w["MouthLowerDownLeft"], w["MouthLowerDownRight"] = 0.6 * part, 0.5 * part
    w["MouthFrownLeft"], w["MouthFrownRight"] = 0.8 * frown, 0.75 * frown
    w["MouthShrugLower"] = 0.6 * frown
    w["MouthRollLower"] = 0.4 * frown
    w["BrowInnerUp"] = 0.4 * funnel
    w["BrowDownLeft"] = w["BrowDownRight"] = 0.4 * frown
    w["EyeBlinkLeft"] = w["EyeBlinkRight"] = blink
    rot = dict.fromkeys(HEAD_EYE, 0.0)
    rot["HeadYaw"] = 0.04 * math.sin(2.0 * math.pi * t / 4.0)
    rot["HeadRoll"] = 0.02 * math.sin(math.pi * t / 4.0)
    return w | rot


#: file name -> (seconds, the pose at t)
PERFORMANCES = {"smile_frown_livelink.csv": (SECONDS, pose), "mouth_rig_livelink.csv": (4.0, rig_pose)}


def timecode(k: int) -> str:
    """The timecode of row k: START + k frames, with Live Link Face's sub-frame field .000."""
    h, m, s = START
    total_s, ff = divmod(k, CAPTURE_FPS)
    s += total_s
    m, s = m + s // 60, s % 60
    h, m = h + m // 60, m % 60
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.000"


def main() -> None:
    """Write the CSVs beside this script."""
    for name, (seconds, at) in PERFORMANCES.items():
        lines = [",".join(("Timecode", "BlendShapeCount", *ARKIT, *HEAD_EYE))]
        for k in range(int(round(seconds * CAPTURE_FPS)) + 1):
            values = at(k / CAPTURE_FPS)
            cells = [f"{values[n]:.6f}" for n in (*ARKIT, *HEAD_EYE)]
            lines.append(",".join((timecode(k), str(len(ARKIT) + len(HEAD_EYE)), *cells)))
        (HERE / name).write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
