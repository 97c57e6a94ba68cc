"""Performances in: the ARKit -> ICT map, Live Link Face and time_s CSVs, bad files."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.playback.performance import (
    ARKIT_NAMES,
    ARKIT_TO_ICT,
    ICT_SHAPES,
    PerformanceWarning,
    parse_timecode,
    read_weights_file,
)
from fenics_face.playback.player import weight_matrix

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "meshes" / "performances" / "smile_frown_livelink.csv"
MOUTH = {"Smile": ["mouthSmile_L", "mouthSmile_R"], "Frown": ["mouthFrown_L", "mouthFrown_R"]}


def _write(tmp_path, text, name="perf.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _collect(path, names, **kw):
    """(tracks, warnings) of read_weights_file with a list-collecting warn."""
    seen = []
    tracks = read_weights_file(path, names, warn=seen.append, **kw)
    return tracks, seen


# ---------------------------------------------------------------------------- the name map
def test_arkit_names_are_the_52_and_map_to_ict_shapes():
    assert len(ARKIT_NAMES) == len(set(ARKIT_NAMES)) == 52
    assert set(ARKIT_TO_ICT) == set(ARKIT_NAMES)
    assert len(set(ICT_SHAPES)) == len(ICT_SHAPES) == 53
    unmapped = sorted(n for n, shapes in ARKIT_TO_ICT.items() if not shapes)
    assert unmapped == ["TongueOut"]
    for shapes in ARKIT_TO_ICT.values():
        assert set(shapes) <= set(ICT_SHAPES)
    driven = [s for shapes in ARKIT_TO_ICT.values() for s in shapes]
    assert sorted(driven) == sorted(ICT_SHAPES)        # every ICT shape driven, once


def test_arkit_to_ict_naming_rule_and_both_halves():
    assert ARKIT_TO_ICT["MouthSmileLeft"] == ("mouthSmile_L",)
    assert ARKIT_TO_ICT["MouthSmileRight"] == ("mouthSmile_R",)
    assert ARKIT_TO_ICT["JawOpen"] == ("jawOpen",)
    assert ARKIT_TO_ICT["BrowInnerUp"] == ("browInnerUp_L", "browInnerUp_R")
    assert ARKIT_TO_ICT["CheekPuff"] == ("cheekPuff_L", "cheekPuff_R")
    directions = {"JawLeft", "JawRight", "MouthLeft", "MouthRight"}    # a motion, not a half
    for name, shapes in ARKIT_TO_ICT.items():          # camelCase, Left/Right halves -> _L/_R
        if len(shapes) == 1:
            expected = name[0].lower() + name[1:]
            if name not in directions:
                expected = re.sub(r"Left$", "_L", re.sub(r"Right$", "_R", expected))
            assert shapes[0] == expected


#: the 26 ICT FaceKit shapes the project was given (../shared/data/ict-facekit/SOURCE.md), by name
ICT_GIVEN = ["browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
             "cheekSquint_L", "cheekSquint_R", "jawLeft", "jawOpen", "mouthClose", "mouthFrown_L", "mouthFrown_R",
             "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R", "mouthRollLower",
             "mouthShrugLower", "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthUpperUp_L",
             "mouthUpperUp_R", "noseSneer_L", "noseSneer_R"]


def test_the_given_ict_shapes_are_in_the_shape_list():
    assert len(set(ICT_GIVEN)) == 26 and set(ICT_GIVEN) <= set(ICT_SHAPES)


# ---------------------------------------------------------------------------- Live Link Face
def test_timecode():
    assert parse_timecode("00:00:01:30.000", 60) == pytest.approx(1.5)
    assert parse_timecode("01:02:03:06.5", 60) == pytest.approx(3723 + 6.5 / 60)
    assert parse_timecode("00:00:00:12", 24) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="capture rate"):
        parse_timecode("00:00:00:61.000", 60)
    with pytest.raises(ValueError, match="not a timecode"):
        parse_timecode("1.5", 60)


def test_livelink_is_resampled_onto_playback_frames(tmp_path):
    # 4 captured frames at 60 fps, from 10:00:00:58 (crossing a second), sampled at 30 fps
    csv = _write(tmp_path, "Timecode,BlendShapeCount,MouthSmileLeft,MouthSmileRight,BrowInnerUp,HeadYaw\n"
                           "10:00:00:58.000,61,0.0,0.0,0.2,-0.3\n"
                           "10:00:00:59.000,61,0.3,0.1,0.2,-0.3\n"
                           "10:00:01:00.000,61,0.6,0.2,0.2,0.4\n"
                           "10:00:01:01.000,61,0.9,0.3,0.2,0.4\n")
    tracks, seen = _collect(csv, ["mouthSmile_L", "Smile", "browInnerUp_R"], fps=30.0, compositions=MOUTH)
    assert [f for f, _ in tracks["mouthSmile_L"]] == [1.0, 2.0]    # t = 0 and 1/30 s (the last is 0.05 s)
    # mouthSmile_L is a shape of Smile too: the targets share it, and 0.4 mouthSmile_L + 0.2 Smile
    # (= 0.2 (L + R)) is the capture's 0.6 L + 0.2 R (the mean rule gave 0.6 and 0.4: L twice)
    assert [w for _, w in tracks["mouthSmile_L"]] == pytest.approx([0.0, 0.4])
    assert [w for _, w in tracks["Smile"]] == pytest.approx([0.0, 0.2])
    assert [w for _, w in tracks["browInnerUp_R"]] == pytest.approx([0.2, 0.2])
    assert seen == []                         # HeadYaw (radians) and BlendShapeCount are not weights
    n, W = weight_matrix(tracks, ["mouthSmile_L", "Smile", "browInnerUp_R"], None, "perf")
    assert n == 2 and W[1] == pytest.approx([0.4, 0.2, 0.2])


def test_livelink_capture_rate(tmp_path):
    csv = _write(tmp_path, "Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,61,0\n00:00:00:12.000,61,1\n")
    tracks, _ = _collect(csv, ["jawOpen"], fps=24.0, capture_fps=24.0)   # 0.5 s: frames 1..13
    assert len(tracks["jawOpen"]) == 13 and tracks["jawOpen"][6][1] == pytest.approx(0.5)
    with pytest.raises(InputError, match="perf.csv.*line 3.*Timecode.*capture rate"):
        read_weights_file(_write(tmp_path, "Timecode,JawOpen\n00:00:00:00.000,0\n00:00:00:30.000,1\n"),
                          ["jawOpen"], fps=24.0, capture_fps=24.0)


def test_shipped_performance_parses_with_weights_in_range():
    tracks, seen = _collect(SHIPPED, ["Smile", "Frown"], fps=24.0, compositions=MOUTH)
    assert len(seen) == 1 and "TongueOut" in seen[0] and "MouthSmileLeft" not in seen[0]
    n, W = weight_matrix(tracks, ["Smile", "Frown"], None, str(SHIPPED))
    assert n == 73                                        # 3 s at 24 fps
    assert W.min() >= 0.0 and W.max() <= 1.0
    assert W[:, 0].max() > 0.9 and W[:, 1].max() > 0.9    # smile, then frown
    assert W[:, 0].argmax() < W[:, 1].argmax()
    header = SHIPPED.read_text().splitlines()[0].split(",")
    assert header[:2] == ["Timecode", "BlendShapeCount"] and set(ARKIT_NAMES) <= set(header)
    assert "HeadYaw" in header


def test_the_rig_performance_drives_every_rig_target_but_the_base():
    from fenics_face.playback.play_scene import target_compositions
    from fenics_face.playback.player import relative_to_base
    from fenics_face.scene.scene_file import load_scene

    scene = load_scene(ROOT / "meshes" / "ict_rig.toml")
    names = list(scene.targets)
    path = ROOT / "meshes" / "performances" / "mouth_rig_livelink.csv"
    tracks, seen = _collect(path, names, fps=24.0, compositions=target_compositions(scene))
    # the rig has no eyes, brows, cheeks, nose or jawOpen: one warning lists them
    assert len(seen) == 1 and "JawOpen" in seen[0] and "BrowInnerUp" in seen[0] and "MouthFunnel" not in seen[0]
    assert set(tracks) == set(names) - {scene.playback.base}
    n, W = weight_matrix(tracks, names, None, str(path))
    assert n == 97                                        # 4 s at 24 fps
    assert W.min() >= 0.0 and W.max() <= 1.0 and (W.max(axis=0) > 0.25).sum() == len(names) - 1
    W = relative_to_base(W, names, scene.playback.base)
    assert W[0, names.index("neutral")] == 1.0            # the face starts at the neutral


# ---------------------------------------------------------------------------- plain CSVs
def test_time_s_format(tmp_path):
    csv = _write(tmp_path, "time_s,Smile,mouthFrown_L\n0,0,1\n0.5,1,0\n")
    tracks, _ = _collect(csv, ["Smile", "Frown"], fps=10.0, compositions=MOUTH)
    assert [f for f, _ in tracks["Smile"]] == [float(f) for f in range(1, 7)]
    assert tracks["Smile"][2][1] == pytest.approx(0.4)     # frame 3: t = 0.2 s
    assert tracks["Frown"][0][1] == pytest.approx(0.5)     # mouthFrown_L alone: half the mean


def test_frame_format_unchanged_and_mapped(tmp_path):
    csv = _write(tmp_path, "frame,Smile\n1,0\n4,0.6\n")
    assert read_weights_file(csv, ["Smile", "Frown"], fps=24.0) == {"Smile": [(1.0, 0.0), (4.0, 0.6)]}
    ict = _write(tmp_path, "frame,mouthSmile_L,mouthSmile_R\n1,0,0\n5,1,0.5\n", "ict.csv")
    tracks, _ = _collect(ict, ["Smile"], fps=24.0, compositions=MOUTH)
    assert tracks == {"Smile": [(1.0, 0.0), (5.0, 0.75)]}
    with pytest.raises(InputError, match="bad.csv.*Smile.*outside"):     # frame files stay strict
        read_weights_file(_write(tmp_path, "frame,Smile\n1,1.5\n", "bad.csv"), ["Smile"], fps=24.0)


# ---------------------------------------------------------------------------- bad files
def test_out_of_range_values_are_clipped_with_one_warning(tmp_path):
    csv = _write(tmp_path, "time_s,Smile,Frown\n0,-0.2,0.5\n0.1,1.3,0.5\n0.2,1.1,0.5\n")
    with pytest.warns(PerformanceWarning, match=r"perf.csv: column 'Smile': 3 value\(s\) outside \[0, 1\]") as rec:
        tracks = read_weights_file(csv, ["Smile", "Frown"], fps=10.0)
    assert len(rec) == 1
    assert [w for _, w in tracks["Smile"]] == pytest.approx([0.0, 1.0, 1.0])


def test_unknown_columns_are_warned_once(tmp_path):
    csv = _write(tmp_path, "Timecode,BlendShapeCount,MouthSmileLeft,TongueOut,Wink,EyeBlinkLeft\n"
                           "00:00:00:00.000,61,0.1,0,0,0\n00:00:00:01.000,61,0.2,0,0,0\n")
    tracks, seen = _collect(csv, ["mouthSmile_L"], fps=60.0)
    assert list(tracks) == ["mouthSmile_L"]
    assert len(seen) == 1 and "3 column(s) drive no target" in seen[0]
    assert all(n in seen[0] for n in ("TongueOut", "Wink", "EyeBlinkLeft"))


@pytest.mark.parametrize("text, problem", [
    ("", "empty"),
    ("time_s,Smile\n", "no rows"),
    ("Smile,Frown\n0,1\n", "first column must be 'frame'.*'time_s'"),
    ("BlendShapeCount,JawOpen\n61,0.5\n", "needs a 'Timecode' column"),
    ("time_s,Smile\n0,0.1\n0.1,abc\n", "line 3, column 'Smile': 'abc' is not a number"),
    ("time_s,Smile\n0,0.1\n0.1,\n", "line 3, column 'Smile': '' is not a number"),
    ("time_s,Smile\n0,nan\n", "line 2, column 'Smile': 'nan' is not a number"),
    ("time_s,Smile\n0,0.1\n0.2,0.1\n0.2,0.3\n", "line 4: the time '0.2' does not increase"),
    ("time_s,Smile\n-1,0.1\n", "line 2, column time_s.*>= 0"),
    ("time_s,Smile\n0,0.1,0.3\n", "line 2: expected 2 columns, got 3"),
    ("Timecode,JawOpen\n00:00:00:02.000,0\n00:00:00:01.000,1\n", "line 3: the time .* does not increase"),
    ("Timecode,JawOpen\nnoon,0\n", "line 2, column Timecode: 'noon' is not a timecode"),
    ("time_s,Wink\n0,0.1\n", "no column drives a target"),
])
def test_bad_files_are_one_line_errors(tmp_path, text, problem):
    csv = _write(tmp_path, text, "bad.csv")
    with pytest.raises(InputError, match="bad.csv.*" + problem) as info:
        read_weights_file(csv, ["Smile", "jawOpen"], fps=24.0)
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="nope.csv.*not found"):
        read_weights_file(tmp_path / "nope.csv", ["Smile"], fps=24.0)


# ---------------------------------------------------------------------------- the scene's map
def test_scene_playback_shapes(tmp_path):
    from fenics_face.scene.scene_file import load_scene

    scene = load_scene(ROOT / "meshes" / "ict_mouth.toml")
    assert scene.playback.shapes == {k: tuple(v) for k, v in MOUTH.items()}
    text = (ROOT / "meshes" / "ict_mouth.toml").read_text()
    bad = tmp_path / "ict_mouth.toml"
    for npz in ("ict_mouth.npz", "ict_mouth_flesh_4.8mm.npz", "ict_mouth_flesh_8mm.npz"):
        (tmp_path / npz).symlink_to(ROOT / "meshes" / npz)
    bad.write_text(text.replace('Frown = ["mouthFrown_L", "mouthFrown_R"]', 'Wink = ["eyeBlink_L"]'))
    with pytest.raises(InputError, match=r"shapes.Wink.*names no target"):
        load_scene(bad)
    bad.write_text(text.replace('Frown = ["mouthFrown_L", "mouthFrown_R"]', "Frown = []"))
    with pytest.raises(InputError, match=r"shapes.Frown.*non-empty list"):
        load_scene(bad)


def test_frame_format_stays_strict_on_unknown_columns(tmp_path):
    csv = _write(tmp_path, "frame,Smile,Smirk\n1,0,0\n3,1,1\n")
    tracks = read_weights_file(csv, ["Smile"], fps=24.0, compositions=MOUTH)
    assert set(tracks) == {"Smile", "Smirk"}              # unchanged: weight_matrix refuses Smirk
    with pytest.raises(InputError, match="Smirk.*unknown target"):
        weight_matrix(tracks, ["Smile"], None, str(csv))


# ---------------------------------------------------------------------------- summed targets
#: the lips scene's targets as sums of source shapes (meshes/ict_lips.toml [targets])
LIPS = {"jawOpen": ["jawOpen"], "jawOpen_mouthClose": ["jawOpen", "mouthClose"],
        "mouthLowerDown": ["mouthLowerDown_L", "mouthLowerDown_R"]}
LIPS_NAMES = list(LIPS)


def _first_weights(tracks):
    return {n: t[0][1] for n, t in tracks.items()}


def test_shape_weights_become_the_weights_of_summed_targets(tmp_path):
    """jawOpen 0.8 + mouthClose 0.5 -> jawOpen 0.3, jawOpen_mouthClose 0.5 (their sum plays the
    capture: 0.3 jawOpen + 0.5 (jawOpen + mouthClose)); mouthLowerDown_L = _R = 0.4 -> 0.4."""
    csv = _write(tmp_path, "time_s,jawOpen,mouthClose,mouthLowerDown_L,mouthLowerDown_R\n"
                           "0,0.8,0.5,0.4,0.4\n0.5,0,0,0,0\n")
    tracks, seen = _collect(csv, LIPS_NAMES, fps=24.0, compositions=LIPS)
    w = _first_weights(tracks)
    assert seen == []
    assert w["jawOpen"] == pytest.approx(0.3, abs=1e-15) and w["jawOpen_mouthClose"] == pytest.approx(0.5, abs=1e-15)
    assert w["mouthLowerDown"] == 0.4                            # one target alone: the mean, exactly
    assert w["jawOpen"] + w["jawOpen_mouthClose"] == pytest.approx(0.8, abs=1e-15)
    # the same capture as Live Link Face columns (ARKit names) and as a frame file of shapes
    live = _write(tmp_path, "Timecode,BlendShapeCount,JawOpen,MouthClose,MouthLowerDownLeft,MouthLowerDownRight\n"
                            "00:00:00:00.000,61,0.8,0.5,0.4,0.4\n00:00:00:30.000,61,0,0,0,0\n", "live.csv")
    frame = _write(tmp_path, "frame,jawOpen,mouthClose,mouthLowerDown_L,mouthLowerDown_R\n1,0.8,0.5,0.4,0.4\n"
                             "13,0,0,0,0\n", "frame.csv")
    for path in (live, frame):
        other, seen = _collect(path, LIPS_NAMES, fps=24.0, compositions=LIPS)
        assert seen == [] and _first_weights(other) == pytest.approx(w, abs=1e-15)


def test_a_lopsided_smile_on_the_sum_of_halves_is_the_mean_without_a_warning(tmp_path):
    csv = _write(tmp_path, "time_s,mouthSmile_L,mouthSmile_R,mouthFrown_L\n0,1.0,0.5,0.3\n0.1,0.2,0.1,0\n")
    tracks, seen = _collect(csv, ["Smile", "Frown"], fps=10.0, compositions=MOUTH)
    assert seen == []
    assert [w for _, w in tracks["Smile"]] == [0.75, (0.2 + 0.1) / 2]     # the mean rule's digits
    assert tracks["Frown"][0][1] == 0.15                                   # a missing half counts 0


def test_an_unreachable_combination_is_the_nearest_sum_warned_once(tmp_path):
    """mouthClose without jawOpen needs jawOpen at a negative weight: the nearest non-negative
    sum is jawOpen_mouthClose 0.25 (min (w1 + w2)^2 + (w2 - 0.5)^2 over w >= 0), one warning."""
    csv = _write(tmp_path, "time_s,jawOpen,mouthClose\n0,0,0.5\n0.1,0,0.5\n0.2,0.6,0.2\n")
    tracks, seen = _collect(csv, LIPS_NAMES, fps=10.0, compositions=LIPS)
    assert len(seen) == 1 and "2 row(s)" in seen[0] and "jawOpen_mouthClose" in seen[0] and "negative" in seen[0]
    assert tracks["jawOpen"][0][1] == pytest.approx(0.0, abs=1e-15)
    assert tracks["jawOpen_mouthClose"][0][1] == pytest.approx(0.25, abs=1e-15)
    assert tracks["jawOpen"][2][1] == pytest.approx(0.4, abs=1e-15)           # reachable again
    assert tracks["jawOpen_mouthClose"][2][1] == pytest.approx(0.2, abs=1e-15)
    assert "mouthLowerDown" not in tracks                                     # no shape of it: no track


def test_the_lips_scene_compositions_come_from_its_targets():
    from fenics_face.playback.play_scene import target_compositions
    from fenics_face.scene.scene_file import load_scene

    comp = target_compositions(load_scene(ROOT / "meshes" / "ict_lips.toml"))
    for name, shapes in LIPS.items():
        assert comp[name] == tuple(shapes)
    assert target_compositions(load_scene(ROOT / "meshes" / "ict_mouth.toml")) == {k: tuple(v)
                                                                                 for k, v in MOUTH.items()}


def test_the_lips_playback_is_the_rule_of_its_source_shapes(tmp_path):
    """meshes/ict_lips.toml's [playback.weights] are the target weights of the source-shape
    keyframes jawOpen 0 -> 1 (frame 10) held to 16 -> 0 (25), mouthClose 0 to frame 10 -> 1
    (16) -> 0 (25): on every frame of the second."""
    from fenics_face.scene.scene_file import load_scene

    scene = load_scene(ROOT / "meshes" / "ict_lips.toml")
    names = list(scene.targets)
    csv = _write(tmp_path, "frame,jawOpen,mouthClose\n1,0,0\n10,1,0\n16,1,1\n25,0,0\n")
    tracks, seen = _collect(csv, names, fps=24.0, compositions=LIPS)
    assert seen == []
    assert scene.playback.frames == 25 and scene.playback.fps == 24.0 and scene.playback.mode == "dynamic"
    n, W = weight_matrix(tracks, names, 25, str(csv))
    n_scene, W_scene = weight_matrix(scene.playback.weights, names, 25, "ict_lips.toml")
    assert n == n_scene == 25 and np.abs(W - W_scene).max() < 1e-15
    jaw = W[:, names.index("jawOpen")] + W[:, names.index("jawOpen_mouthClose")]   # the jaw's opening
    assert jaw.max() == 1.0 and jaw[0] == jaw[-1] == 0.0
