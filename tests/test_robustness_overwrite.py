"""No command replaces an output file it did not write (docs/robustness.md, "How outputs are
written").

For every kind of output file a command names: (a) a file another tool wrote under the
output's name (the right suffix) is refused before any work starts, with one line naming the
option and the way out, exit 1, and is left byte-identical; (b) talkface's own earlier output is
replaced by a re-run without a flag; (c) ``--overwrite`` replaces the foreign file. The
recognisers are also checked on files other tools made *from* talkface's (a re-encode that
copies the comment tag, an ezc3d rewrite with a moved marker, an edited glb, a CSV saved with
other decimals or line ends, an edited rig), and the marked files are read back by independent
readers (ffmpeg, ezc3d, the ``c3d`` package, trimesh, pygltflib, Python's csv).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from corpus_helpers import REPO, builtin_or_skip

from talkface.corpus.formats import is_talkface_c3d, read_c3d, write_c3d
from talkface.errors import DataError
from talkface.io import (
    check_outputs,
    is_talkface_artifact,
    is_talkface_json,
    mark_json,
    save_artifact,
)
from talkface.synthesis.export import (
    LIVE_LINK_FACE_COLUMNS,
    is_talkface_arkit_csv,
    is_talkface_glb,
    is_talkface_markers_csv,
    write_arkit_csv,
    write_glb,
    write_markers_csv,
)
from talkface.synthesis.render.media import is_talkface_mp4, probe_media, write_mp4

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"
ARCTIC = Path(__file__).parent / "fixtures" / "arctic" / "arctic_a0007.wav"


def run(*args):
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True)


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def refused(r, path: Path, option: str) -> str:
    """One line, exit 1, naming the file, the option and how to go on."""
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith(f"talkface: {path}: {option} exists and talkface did not write it")
    assert "--overwrite" in line and "nothing was changed" in line
    return line


def ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def realdata() -> Path | None:
    for c in (os.environ.get("TALKFACE_REALDATA"), REPO.parent / "shared" / "realdata",
              REPO.parent.parent / "shared" / "realdata"):
        if c and (Path(c) / "c3d").is_dir():
            return Path(c)
    return None


# -- files other tools write -------------------------------------------------------------------

def foreign_mp4(path: Path) -> Path:
    """An MP4 made by ffmpeg itself (imageio-ffmpeg's binary), with a comment of its own."""
    subprocess.run([ffmpeg(), "-y", "-loglevel", "error", "-f", "lavfi", "-i",
                    "testsrc=size=64x48:rate=10", "-t", "1", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", "-metadata", "comment=my holiday", str(path)], check=True)
    return path


def foreign_c3d(path: Path) -> Path:
    """A real capture (Vicon, from ../shared/realdata) if present, else one ezc3d writes."""
    real = realdata()
    if real is not None:
        shutil.copyfile(real / "c3d" / "Vicon.c3d", path)
        return path
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["A", "B"]
    c["data"]["points"] = np.ones((4, 2, 10))
    c.write(str(path))
    return path


def foreign_markers_csv(path: Path, labels=("UL", "LL")) -> Path:
    """A marker CSV with talkface's header, written by hand with Python's csv module."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["frame", "time"] + [f"{lb}_{ax}" for lb in labels for ax in "XYZ"])
        for i in range(5):
            w.writerow([i, round(i / 120, 4)] + [f"{v:.3f}" for v in np.arange(3 * len(labels))])
    return path


def foreign_arkit_csv(path: Path) -> Path:
    """A capture as the Live Link Face app records it: the same header, a moving head."""
    rng = np.random.default_rng(1)
    with open(path, "w", newline="") as fh:
        fh.write(",".join(LIVE_LINK_FACE_COLUMNS) + "\n")
        for i in range(6):
            shapes = ",".join(f"{v:.8f}" for v in rng.uniform(0, 1, 52))
            rot = ",".join(f"{v:.8f}" for v in rng.normal(0, 0.1, 9))
            fh.write(f"15:25:04:{i:02d}.626,61,{shapes},{rot}\n")
    return path


def foreign_glb(path: Path) -> Path:
    import trimesh

    trimesh.creation.box().export(str(path))
    return path


def foreign_json(path: Path) -> Path:
    """The built-in rig, copied: a valid rig talkface did not write."""
    shutil.copyfile(REPO / "data" / "face" / "markers.json", path)
    return path


def foreign_npz(path: Path) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, lpcc=np.zeros((3, 15)))
    return path


# -- the recognisers, and the marks read back by other readers ---------------------------------

def test_mp4_mark_survives_players_and_a_copy_made_by_ffmpeg_is_not_ours(tmp_path):
    frames = [np.full((48, 64, 3), 20 * i, np.uint8) for i in range(10)]
    own = write_mp4(tmp_path / "own.mp4", frames, fps=10, audio_samples=np.zeros(16000),
                    audio_rate=16000)
    assert is_talkface_mp4(own)
    info = subprocess.run([ffmpeg(), "-hide_banner", "-i", str(own)], capture_output=True,
                          text=True).stderr
    assert "comment         : talkface 0.1.0 sha256 " in info  # ffmpeg reads the tag
    media = probe_media(own)  # and decodes every frame and the speech as before
    assert media["video_frames"] == 10 and media["streams"] == [("video", "h264"),
                                                                ("audio", "aac")]
    assert abs(media["audio_duration"] - 1.0) < 0.05
    # ffmpeg copies the comment into what it makes from the file: still not talkface's
    for name, codec in (("reencoded", ["-c:v", "libx264"]), ("remuxed", ["-c", "copy"]),
                        ("cut", ["-t", "0.5", "-c", "copy"])):
        copy = tmp_path / f"{name}.mp4"
        subprocess.run([ffmpeg(), "-y", "-loglevel", "error", "-i", str(own), *codec,
                        str(copy)], check=True)
        tags = subprocess.run([ffmpeg(), "-hide_banner", "-i", str(copy)],
                              capture_output=True, text=True).stderr
        assert "talkface 0.1.0 sha256" in tags, name  # the mark was copied along
        assert not is_talkface_mp4(copy), name
    flipped = bytearray(own.read_bytes())
    flipped[-200] ^= 1
    (tmp_path / "flipped.mp4").write_bytes(bytes(flipped))
    (tmp_path / "short.mp4").write_bytes(own.read_bytes()[:len(flipped) // 2])
    (tmp_path / "text.mp4").write_text("not a video")
    for name in ("flipped", "short", "text"):
        assert not is_talkface_mp4(tmp_path / f"{name}.mp4"), name
    assert not is_talkface_mp4(foreign_mp4(tmp_path / "ffmpeg.mp4"))


def test_c3d_mark_reads_back_in_ezc3d_and_c3d_and_a_rewrite_is_not_ours(tmp_path, rng):
    import c3d as c3d_package
    import ezc3d

    pts = rng.normal(0, 30, (40, 3, 3))
    pts[5, 1] = np.nan
    own = write_c3d(tmp_path / "own.c3d", pts, ["UL", "LL", "JAW"], 120.0)
    assert is_talkface_c3d(own)
    e = ezc3d.c3d(str(own))
    man = e["parameters"]["MANUFACTURER"]
    assert man["COMPANY"]["value"] == ["talkface"] and man["SOFTWARE"]["value"] == ["talkface"]
    assert len(e["parameters"]["TALKFACE"]["FILE_SHA256"]["value"][0]) == 64
    np.testing.assert_allclose(np.transpose(e["data"]["points"][:3], (2, 1, 0)), pts,
                               atol=1e-4)
    with open(own, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "No analog data found in file."
        reader = c3d_package.Reader(fh)
        assert [s.strip() for s in reader.point_labels] == ["UL", "LL", "JAW"]
        frames = np.array([p for _, p, _ in reader.read_frames()])
    xyz = frames[:, :, :3].copy()
    xyz[frames[:, :, 3] < 0] = np.nan
    np.testing.assert_allclose(xyz, pts, atol=1e-4)
    np.testing.assert_allclose(read_c3d(own).points, pts, atol=1e-4)
    # a script that moves one marker and saves with ezc3d keeps every parameter, the mark too
    e["data"]["points"][0, 0, 7] += 1.0
    e.write(str(tmp_path / "edited.c3d"))
    assert ezc3d.c3d(str(tmp_path / "edited.c3d"))["parameters"]["MANUFACTURER"][
        "SOFTWARE"]["value"] == ["talkface"]
    assert not is_talkface_c3d(tmp_path / "edited.c3d")
    assert not is_talkface_c3d(foreign_c3d(tmp_path / "foreign.c3d"))
    real = realdata()
    for name in ("Optotrak", "Qualisys", "Vicon") if real else ():
        assert not is_talkface_c3d(real / "c3d" / f"{name}.c3d"), name
    (tmp_path / "text.c3d").write_text("x" * 2000)
    assert not is_talkface_c3d(tmp_path / "text.c3d")


def test_glb_mark_reads_back_in_trimesh_and_pygltflib_and_an_edit_is_not_ours(tmp_path, rng):
    import pygltflib
    import trimesh

    neutral = rng.normal(0, 50, (12, 3))
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8], [8, 9, 10], [9, 10, 11]])
    verts = neutral[None] + rng.normal(0, 2, (25, 12, 3))
    own = tmp_path / "own.glb"
    write_glb(own, verts, faces, neutral=neutral)
    assert is_talkface_glb(own)
    scene = trimesh.load(str(own))
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(geom.vertices, neutral * 1e-3, atol=1e-6)  # metres
    doc = pygltflib.GLTF2().load(str(own))
    assert doc.asset.generator == "talkface 0.1.0" and doc.asset.version == "2.0"
    doc.materials[0].name = "mine"  # an edit that keeps the asset, and so the mark
    doc.save_binary(str(tmp_path / "edited.glb"))
    assert pygltflib.GLTF2().load(str(tmp_path / "edited.glb")).asset.generator == \
        "talkface 0.1.0"
    assert not is_talkface_glb(tmp_path / "edited.glb")
    scene.export(str(tmp_path / "trimesh.glb"))
    assert not is_talkface_glb(tmp_path / "trimesh.glb")
    assert not is_talkface_glb(foreign_glb(tmp_path / "box.glb"))
    forged = pygltflib.GLTF2().load(str(tmp_path / "trimesh.glb"))  # the name alone: not ours
    forged.asset.generator = "talkface 0.1.0"
    forged.save_binary(str(tmp_path / "forged.glb"))
    assert not is_talkface_glb(tmp_path / "forged.glb")


def test_csv_rule_recognises_only_the_writers_own_lines(tmp_path, rng):
    labels = ["UL", "LL", "JAW"]
    pts = rng.normal(0, 30, (50, 3, 3))
    pts[4, 2] = np.nan
    own = write_markers_csv(tmp_path / "own.csv", pts, labels)
    assert is_talkface_markers_csv(own) and not is_talkface_arkit_csv(own)
    with open(own, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:5] == ["frame", "time", "UL_X", "UL_Y", "UL_Z"] and len(rows) == 51
    back = np.array([[float(v) if v else np.nan for v in row[2:]] for row in rows[1:]])
    np.testing.assert_allclose(back.reshape(50, 3, 3), pts, atol=5e-5)
    # the same numbers saved by Python's csv (CRLF), or with other decimals: not ours
    with open(tmp_path / "crlf.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    text = own.read_text()
    (tmp_path / "decimals.csv").write_text(text.replace(rows[3][4], f"{float(rows[3][4]):.3f}"))
    (tmp_path / "cut.csv").write_text(text[:len(text) // 2])
    (tmp_path / "noheader.csv").write_text(text.split("\n", 1)[1])
    for name in ("crlf", "decimals", "cut", "noheader"):
        assert not is_talkface_markers_csv(tmp_path / f"{name}.csv"), name
    assert not is_talkface_markers_csv(foreign_markers_csv(tmp_path / "hand.csv"))

    from talkface.synthesis.blendshapes import ARKIT_NAMES

    arkit = write_arkit_csv(tmp_path / "arkit.csv", ARKIT_NAMES, rng.uniform(0, 1, (90, 52)))
    assert is_talkface_arkit_csv(arkit) and not is_talkface_markers_csv(arkit)
    with open(arkit, newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == LIVE_LINK_FACE_COLUMNS and all(len(r) == 63 for r in rows)
    assert not is_talkface_arkit_csv(foreign_arkit_csv(tmp_path / "capture.csv"))
    moved = arkit.read_text().split("\n")
    moved[3] = moved[3][:-len("0.00000000")] + "0.01000000"  # one eye rotation
    (tmp_path / "moved.csv").write_text("\n".join(moved))
    assert not is_talkface_arkit_csv(tmp_path / "moved.csv")


def test_json_and_artifact_marks(tmp_path):
    doc = json.loads((REPO / "data" / "face" / "markers.json").read_text())
    (tmp_path / "own.json").write_text(json.dumps(mark_json(doc), indent=1))
    assert is_talkface_json(tmp_path / "own.json")
    edited = json.loads((tmp_path / "own.json").read_text())
    assert edited["generator"]["name"] == "talkface"
    edited["markers"].popitem()
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    assert not is_talkface_json(tmp_path / "edited.json")
    assert not is_talkface_json(foreign_json(tmp_path / "copy.json"))
    save_artifact(tmp_path / "own.npz", kind="x", version=1, arrays={"a": np.arange(3.0)})
    assert is_talkface_artifact(tmp_path / "own.npz")
    assert not is_talkface_artifact(foreign_npz(tmp_path / "numpy.npz"))
    raw = bytearray((tmp_path / "own.npz").read_bytes())
    with np.load(tmp_path / "own.npz") as z:  # an array edited, the header kept
        header = z["__header__"]
    with open(tmp_path / "tampered.npz", "wb") as fh:
        np.savez(fh, __header__=header, a=np.arange(3.0) + 1)
    assert raw and not is_talkface_artifact(tmp_path / "tampered.npz")


def test_check_outputs_replaces_only_what_its_recogniser_accepts(tmp_path):
    mine = tmp_path / "mine.csv"
    mine.write_text("my data\n")
    before = digest(mine)
    with pytest.raises(DataError, match=r"--csv exists and talkface did not write it.*"
                                        r"--overwrite"):
        check_outputs({"--csv": (mine, (".csv",), is_talkface_markers_csv)})
    with pytest.raises(DataError, match="did not write it"):  # no recogniser: never ours
        check_outputs({"--csv": (mine, (".csv",), None)})

    def broken(path):
        raise ValueError("a recogniser tripping over a strange file")

    with pytest.raises(DataError, match="did not write it"):
        check_outputs({"--csv": (mine, (".csv",), broken)})
    check_outputs({"--csv": (mine, (".csv",), None)}, overwrite=True)
    check_outputs({"--csv": (mine, (".csv",), lambda p: True)})
    check_outputs({"--csv": (tmp_path / "new.csv", (".csv",), None)})  # a new name
    assert digest(mine) == before


def test_a_file_made_under_an_output_name_while_the_command_works_is_kept(tmp_path):
    """Checked at the start, written at the end: what happens to the name in between counts."""
    pts, labels = np.zeros((3, 1, 3)), ["A"]
    out = tmp_path / "m.csv"
    check_outputs({"--csv": (out, (".csv",), is_talkface_markers_csv)})
    out.write_text("someone else's\n")  # another program, while the command works
    with pytest.raises(DataError, match="created or changed by another program while"):
        write_markers_csv(out, pts, labels)
    assert out.read_text() == "someone else's\n" and sorted(tmp_path.iterdir()) == [out]
    own = write_markers_csv(tmp_path / "own.csv", pts, labels)
    check_outputs({"--csv": (own, (".csv",), is_talkface_markers_csv)})
    os.replace(foreign_markers_csv(tmp_path / "x.csv"), own)  # talkface's file replaced
    before = digest(own)
    with pytest.raises(DataError, match="created or changed by another program while"):
        write_markers_csv(own, pts, labels)
    assert digest(own) == before
    # unchanged since the check: written; and once written, the name is free again
    fresh = tmp_path / "fresh.csv"
    check_outputs({"--csv": (fresh, (".csv",), is_talkface_markers_csv)})
    write_markers_csv(fresh, pts, labels)
    fresh.unlink()
    fresh.write_text("mine now\n")
    write_markers_csv(fresh, pts, labels)  # a library call of its own: no command's check
    assert is_talkface_markers_csv(fresh)


# -- the commands --------------------------------------------------------------------------------

ANIMATE_OUTPUTS = {  # option: (file name, writer of a foreign file, recogniser)
    "-o": ("v.mp4", foreign_mp4, is_talkface_mp4),
    "--markers": ("m.c3d", foreign_c3d, is_talkface_c3d),
    "--csv": ("m.csv", foreign_markers_csv, is_talkface_markers_csv),
    "--glb": ("g.glb", foreign_glb, is_talkface_glb),
    "--arkit": ("a.csv", foreign_arkit_csv, is_talkface_arkit_csv),
}


def animate_args(folder: Path) -> list:
    out = []
    for option, (name, _, _) in ANIMATE_OUTPUTS.items():
        out += [option, folder / name]
    return out + ["--size", 64]


@pytest.mark.parametrize("option", list(ANIMATE_OUTPUTS))
def test_animate_refuses_a_foreign_file_before_any_work(tmp_path, option):
    """Each output alone: refused before the model is read (the model folder does not exist),
    nothing else written, the foreign file byte-identical."""
    name, make, _ = ANIMATE_OUTPUTS[option]
    foreign = make(tmp_path / name)
    before = digest(foreign)
    r = run("animate", ARCTIC, "--model", tmp_path / "no-model", *animate_args(tmp_path))
    refused(r, foreign, option)
    assert digest(foreign) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no other output, no temp


def test_animate_replaces_its_own_outputs_and_foreign_ones_only_with_overwrite(tmp_path):
    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model data/models/chmm-3x3-a1 is not present")
    audio = builtin_or_skip() / "utt0313.flac"
    foreign = {opt: make(tmp_path / name) for opt, (name, make, _) in ANIMATE_OUTPUTS.items()}
    before = {opt: digest(p) for opt, p in foreign.items()}
    # with the real model too, the first foreign output stops everything before the work
    r = run("animate", audio, "--model", MODEL, *animate_args(tmp_path))
    refused(r, foreign["-o"], "-o")
    assert {opt: digest(p) for opt, p in foreign.items()} == before
    # (c) --overwrite replaces them all
    r = run("animate", audio, "--model", MODEL, *animate_args(tmp_path), "--overwrite")
    assert r.returncode == 0, r.stderr
    for opt, (name, _, recognise) in ANIMATE_OUTPUTS.items():
        assert digest(tmp_path / name) != before[opt] and recognise(tmp_path / name), opt
    # (b) a re-run without the flag replaces talkface's own files (new files: new inodes)
    inodes = {opt: os.stat(tmp_path / name).st_ino for opt, (name, _, _) in
              ANIMATE_OUTPUTS.items()}
    r = run("animate", audio, "--model", MODEL, *animate_args(tmp_path))
    assert r.returncode == 0, r.stderr
    for opt, (name, _, recognise) in ANIMATE_OUTPUTS.items():
        assert os.stat(tmp_path / name).st_ino != inodes[opt] and recognise(tmp_path / name)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        name for name, _, _ in ANIMATE_OUTPUTS.values())
    # the library call refuses as the command does
    from talkface.app.animate import animate_file
    from talkface.model import TalkingFaceModel

    mine = foreign_markers_csv(tmp_path / "mine.csv")
    with pytest.raises(DataError, match="markers_csv exists and talkface did not write it"):
        animate_file(TalkingFaceModel.load(MODEL), audio, markers_csv=mine)


def test_features_extract_replaces_only_its_own_file(tmp_path):
    out = foreign_npz(tmp_path / "f.npz")
    before = digest(out)
    refused(run("features", "extract", ARCTIC, "-o", out), out, "-o")
    assert digest(out) == before
    r = run("features", "extract", ARCTIC, "-o", out, "--overwrite")
    assert r.returncode == 0, r.stderr
    assert is_talkface_artifact(out)
    inode = os.stat(out).st_ino
    r = run("features", "extract", ARCTIC, "-o", out)
    assert r.returncode == 0, r.stderr
    assert os.stat(out).st_ino != inode


def test_face_place_replaces_only_its_own_rig(tmp_path):
    from talkface.synthesis.mesh import load_face_mesh, load_face_rig

    mesh = load_face_mesh()
    xyz = mesh.vertices[np.argmax(mesh.vertices[:, 2])]
    out = foreign_json(tmp_path / "rig.json")
    before = digest(out)
    refused(run("face", "place", "NEW", *xyz, "-o", out), out, "-o")
    assert digest(out) == before
    r = run("face", "place", "NEW", *xyz, "-o", out, "--overwrite")
    assert r.returncode == 0, r.stderr
    assert is_talkface_json(out) and "NEW" in load_face_rig(out).names  # still a rig
    inode = os.stat(out).st_ino
    r = run("face", "place", "NEW", *xyz, "-o", out)
    assert r.returncode == 0, r.stderr
    assert os.stat(out).st_ino != inode


def test_every_command_writing_a_named_file_offers_overwrite():
    """One option, one meaning; demo's older --force is the same option."""
    from talkface.app.cli import build_parser

    parser = build_parser()
    for argv in (["animate", "x.wav", "--model", "m", "--markers", "m.c3d"],
                 ["features", "extract", "x.wav", "-o", "f.npz"],
                 ["face", "place", "P", "0", "0", "0", "-o", "r.json"], ["demo"]):
        assert parser.parse_args(argv).overwrite is False
        assert parser.parse_args([*argv, "--overwrite"]).overwrite is True
    assert parser.parse_args(["demo", "--force"]).overwrite is True
