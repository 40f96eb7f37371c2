"""`talkface animate` and `talkface demo` with the shipped model: outputs and bad input."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from corpus_helpers import REPO, builtin_or_skip

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"
# ARPAbet -> SAMPA, for the real English recording (a user's mapping, by hand)
ARPABET_MAP = """AA1 a:
AH0 @
B b
DH d
EH1 E
ER0 6
IH1 I
IY0 i:
JH S
L l
PT p
R R
"""


def run(*args):
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True)


@pytest.fixture(scope="module")
def model_dir():
    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model data/models/chmm-3x3-a1 is not present")
    return MODEL


@pytest.fixture(scope="module")
def held_out(model_dir):
    root = builtin_or_skip()
    uid = json.loads((model_dir / "model.json").read_text())["meta"]["held_out"][0]
    return root / f"{uid}.flac", root / f"{uid}.TextGrid", root / f"{uid}.c3d"


def test_animate_writes_video_markers_and_glb(tmp_path, model_dir, held_out):
    from talkface.corpus.formats import read_c3d
    from talkface.synthesis.render import probe_media

    audio, labels, c3d = held_out
    out = tmp_path / "o.mp4"
    r = run("animate", audio, "--model", model_dir, "--labels", labels, "-o", out,
            "--markers", tmp_path / "m.c3d", "--csv", tmp_path / "m.csv",
            "--glb", tmp_path / "m.glb", "--compare", c3d, "--size", 192)
    assert r.returncode == 0, r.stderr
    info = probe_media(out)
    kinds = [k for k, _ in info["streams"]]
    assert kinds.count("video") == 1 and kinds.count("audio") == 1
    import soundfile as sf

    speech = sf.info(str(audio)).duration
    assert abs(info["video_duration"] - speech) <= 1 / 30 + 1e-3
    assert abs(info["audio_duration"] - speech) <= 1 / 30 + 0.03  # AAC priming / frame padding
    m = read_c3d(tmp_path / "m.c3d")
    assert m.rate == 120.0 and "UL" in m.labels and np.isfinite(m.points).all()
    header = (tmp_path / "m.csv").read_text().splitlines()[0]
    assert header.startswith("frame,time,UL_X,UL_Y,UL_Z")
    import trimesh

    scene = trimesh.load(tmp_path / "m.glb")
    assert len(scene.geometry) == 1


@pytest.mark.slow
def test_speech_without_labels_is_recognised(tmp_path, model_dir, held_out):
    from talkface.corpus.formats import read_c3d

    audio, labels, _ = held_out
    alone = tmp_path / audio.name
    shutil.copy(audio, alone)  # no label file beside it
    r = run("animate", alone, "--model", model_dir, "--phones", "loop", "--markers",
            tmp_path / "rec.c3d")
    assert r.returncode == 0, r.stderr
    assert "recognised from the audio by the model's phone loop" in r.stdout
    r2 = run("animate", audio, "--model", model_dir, "--markers", tmp_path / "lab.c3d")
    assert r2.returncode == 0 and f"from {labels}" in r2.stdout
    rec, lab = read_c3d(tmp_path / "rec.c3d").points, read_c3d(tmp_path / "lab.c3d").points
    assert rec.shape == lab.shape
    # recognised phones give a different, but closely related, face
    assert not np.array_equal(rec, lab)
    motion_rec, motion_lab = (rec - rec.mean(0)).ravel(), (lab - lab.mean(0)).ravel()
    assert np.corrcoef(motion_rec, motion_lab)[0, 1] > 0.8  # 0.92 on utt0313
    r3 = run("animate", audio, "--model", model_dir, "--recognize", "--phones", "loop",
             "--markers", tmp_path / "rec2.c3d")
    assert r3.returncode == 0 and "phone loop" in r3.stdout
    np.testing.assert_array_equal(read_c3d(tmp_path / "rec2.c3d").points, rec)
    # speech that is not English keeps the loop by default
    r4 = run("animate", alone, "--model", model_dir, "--language", "de", "--markers",
             tmp_path / "rec3.c3d")
    assert r4.returncode == 0 and "phone loop" in r4.stdout
    np.testing.assert_array_equal(read_c3d(tmp_path / "rec3.c3d").points, rec)


@pytest.mark.slow
def test_english_speech_gets_pocketsphinx_phones_or_its_aligned_words(tmp_path, model_dir):
    from talkface.corpus.formats import read_c3d

    arctic = REPO / "tests" / "fixtures" / "arctic"
    audio = tmp_path / "a0009.wav"
    shutil.copy(arctic / "arctic_a0009.wav", audio)
    r = run("animate", audio, "--model", model_dir, "--markers", tmp_path / "ps.c3d")
    assert r.returncode == 0, r.stderr
    assert "by pocketsphinx, English, ARPAbet map" in r.stdout
    (tmp_path / "words.txt").write_text("He turned sharply, and faced Gregson across the table.\n")
    r2 = run("animate", audio, "--model", model_dir, "--transcript", tmp_path / "words.txt",
             "--markers", tmp_path / "al.c3d")
    assert r2.returncode == 0 and "the words aligned by pocketsphinx" in r2.stdout, r2.stderr
    r3 = run("animate", audio, "--model", model_dir, "--text", "He turned sharply, and faced "
             "Gregson across the table", "--markers", tmp_path / "al2.c3d")
    assert r3.returncode == 0, r3.stderr
    al = read_c3d(tmp_path / "al.c3d").points
    np.testing.assert_array_equal(read_c3d(tmp_path / "al2.c3d").points, al)
    # the labels beside the audio, once there, win; the ARCTIC labels map through ARPAbet
    shutil.copy(arctic / "arctic_a0009_phone.lab", tmp_path / "a0009.lab")
    r4 = run("animate", audio, "--model", model_dir, "--markers", tmp_path / "lab.c3d")
    assert r4.returncode == 0 and "a0009.lab, ARPAbet map" in r4.stdout, r4.stderr
    lab, ps = read_c3d(tmp_path / "lab.c3d").points, read_c3d(tmp_path / "ps.c3d").points
    # aligned words are nearer the hand labels' face than free recognition is
    def dist(a):
        return float(np.sqrt(np.mean((a - lab) ** 2)))

    assert dist(al) < dist(ps)
    bad = run("animate", audio, "--model", model_dir, "--text", "he turned zqxv",
              "--markers", tmp_path / "bad.c3d")
    assert bad.returncode == 1 and "zqxv" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "bad.c3d").exists()
    both = run("animate", audio, "--model", model_dir, "--text", "he", "--labels",
               tmp_path / "a0009.lab", "--markers", tmp_path / "both.c3d")
    assert both.returncode != 0 and "not both" in both.stderr


def test_unknown_phone_labels_are_listed(tmp_path, model_dir, held_out, realdata_dir):
    audio = realdata_dir / "speech" / "bobby.wav"
    r = run("animate", audio, "--model", model_dir, "--labels",
            realdata_dir / "speech" / "bobby_phones.TextGrid", "-o", tmp_path / "x.mp4")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    line = r.stderr.strip().splitlines()[-1]
    # the shipped ARPAbet map covers every label but the hand labeller's "PT" (p + t)
    assert "phone labels not in the model's phone set: PT (the ARPAbet map" in line
    assert "AA1" not in line and "--phone-map" in line
    assert not (tmp_path / "x.mp4").exists()


def test_real_recordings_with_phone_map(tmp_path, model_dir, realdata_dir):
    (tmp_path / "map.txt").write_text(ARPABET_MAP)
    # 48 kHz: resampled to the model's 44.1 kHz with a notice
    r = run("animate", realdata_dir / "speech" / "bobby_32bit_48khz.wav", "--model",
            model_dir, "--labels", realdata_dir / "speech" / "bobby_phones.TextGrid",
            "--phone-map", tmp_path / "map.txt", "--markers", tmp_path / "b.c3d")
    assert r.returncode == 0, r.stderr
    assert "resampled from 48000 Hz" in r.stderr and (tmp_path / "b.c3d").is_file()
    # 16 kHz stereo: the band above 8 kHz the 44.1 kHz model learnt is missing (the face
    # may not follow the speech: r ~ 0 against the model-rate result); said in one line
    r = run("animate", realdata_dir / "speech" / "bobby_16bit_16khz_2ch.wav", "--model",
            model_dir, "--labels", realdata_dir / "speech" / "bobby_phones.TextGrid",
            "--phone-map", tmp_path / "map.txt", "--markers", tmp_path / "c.c3d")
    assert r.returncode == 0 and "the band above 8 kHz the model learnt is missing" in r.stderr
    assert (tmp_path / "c.c3d").is_file()


def test_labels_longer_than_audio(tmp_path, model_dir, held_out):
    from talkface.corpus.formats import Segment, read_textgrid, write_textgrid

    audio, labels, _ = held_out
    segs = read_textgrid(labels)
    segs.append(Segment("sil", segs[-1].end, segs[-1].end + 1.0))
    write_textgrid(tmp_path / "long.TextGrid", segs)
    r = run("animate", audio, "--model", model_dir, "--labels", tmp_path / "long.TextGrid",
            "--markers", tmp_path / "m.c3d")
    assert r.returncode == 1 and "labels run past the audio" in r.stderr
    assert str(tmp_path / "long.TextGrid") in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m.c3d").exists()


def test_changed_byte_and_other_version(tmp_path, model_dir, held_out):
    audio, labels, _ = held_out
    bad = tmp_path / "model"
    shutil.copytree(model_dir, bad)
    raw = bytearray((bad / "dbn.npz").read_bytes())
    raw[len(raw) // 2] ^= 0x10
    (bad / "dbn.npz").write_bytes(bytes(raw))
    r = run("animate", audio, "--model", bad, "--labels", labels, "--markers", tmp_path / "m.c3d")
    assert r.returncode == 1 and "checksum mismatch" in r.stderr and "Traceback" not in r.stderr
    other = tmp_path / "model2"
    shutil.copytree(model_dir, other)
    doc = json.loads((other / "model.json").read_text())
    doc["version"] = 0
    (other / "model.json").write_text(json.dumps(doc))
    r = run("animate", audio, "--model", other, "--labels", labels, "--markers", tmp_path / "m.c3d")
    assert r.returncode == 1 and "version 0 is not supported" in r.stderr
    assert not (tmp_path / "m.c3d").exists()


def test_silent_and_clipped_audio_warn(tmp_path, model_dir, held_out):
    import soundfile as sf

    audio, labels, _ = held_out
    y, sr = sf.read(str(audio))
    for name, z in (("silent", y * 1e-5), ("clipped", np.clip(y * 50, -1, 1))):
        sf.write(str(tmp_path / f"{name}.wav"), z, sr)
        r = run("animate", tmp_path / f"{name}.wav", "--model", model_dir, "--labels", labels,
                "--markers", tmp_path / f"{name}.c3d")
        assert "Traceback" not in r.stderr
        assert f"audio is {name}" in r.stderr
        assert r.returncode == 0 and (tmp_path / f"{name}.c3d").is_file()


@pytest.mark.slow
def test_demo_writes_videos_plot_and_table(tmp_path, model_dir):
    builtin_or_skip()
    r = run("demo", "-o", tmp_path / "demo", "--sentences", 1)
    assert r.returncode == 0, r.stderr
    files = {p.name for p in (tmp_path / "demo").iterdir()}
    assert "figure4.png" in files and "metrics.md" in files
    assert any(f.endswith(".mp4") for f in files) and any(f.endswith(".c3d") for f in files)
    assert any(f.endswith(".glb") for f in files)
    assert "recognised phones" in r.stdout
    assert "| utterance | method | r |" in r.stdout
    # the real English recording, animated from its audio alone (pocketsphinx phones)
    assert {"arctic_a0009.mp4", "arctic_a0009.c3d", "arctic_a0009.glb"} <= files
    row = next(line for line in r.stdout.splitlines() if line.startswith("| arctic_a0009"))
    assert "pocketsphinx phones" in row and row.endswith("| - | - | - | - | - |")
    per = re.search(r"pocketsphinx phone error rate ([0-9.]+) \((\d+) / (\d+)\)", r.stdout)
    assert per and int(per[3]) == 38 and float(per[1]) <= 0.5  # bench/phones.py: 15 / 38
    assert (tmp_path / "demo" / "metrics.md").read_text().count("arctic_a0009") >= 3
    # a row per voice condition: the first sentence re-voiced, r against its recorded face
    from talkface.app.demo import VOICE_CONDITIONS

    lines = r.stdout.splitlines()
    first = next(line for line in lines if "12 Hz low-pass (the videos)" in line)
    r_original = float(first.split("|")[3])
    voices = {}
    for name, *_ in VOICE_CONDITIONS:
        row = next(line for line in lines if f", {name} |" in line)
        warp = float(re.search(r"warp ([0-9.]+)\)", row)[1])
        voices[name] = (float(row.split("|")[3]), warp)
    longer, shorter = (voices[n] for n, *_ in VOICE_CONDITIONS[:2])
    # the ML warp undoes the formant change (1 / 0.85 = 1.18, 1 / 1.2 = 0.83) ...
    assert longer[1] > 1.05 and shorter[1] < 0.95
    # ... and the face follows the other vocal tracts nearly as well as the model's own voice
    assert longer[0] > r_original - 0.15 and shorter[0] > r_original - 0.15
    assert all(0.2 < rv <= 1 for rv, _ in voices.values())


def test_demo_figure_draws_the_synthesised_curves(tmp_path, model_dir):
    from talkface.app.demo import run_demo

    builtin_or_skip()
    res = run_demo(tmp_path / "d", n_sentences=1, size=64)
    assert res["figure"] == ["C-HMM spline (paper)", "C-HMM posterior mean",
                             "baseline (true labels)"]


@pytest.mark.slow
def test_markers_the_face_rig_does_not_know(tmp_path, model_dir, held_out):
    from talkface.model import model_document_digest

    # another lab's marker set: one marker has a name the built-in face does not place
    audio, labels, _ = held_out
    other = tmp_path / "model"
    shutil.copytree(model_dir, other)
    doc = json.loads((other / "model.json").read_text())
    doc["labels"] = ["CHEEK_L" if lab == "CKL" else lab for lab in doc["labels"]]
    doc["document_sha256"] = model_document_digest(doc)  # a model trained with these labels
    (other / "model.json").write_text(json.dumps(doc))
    r = run("animate", audio, "--model", other, "--labels", labels, "--glb", tmp_path / "a.glb",
            "--markers", tmp_path / "a.c3d")
    assert r.returncode == 0, r.stderr
    assert "do not move it: CHEEK_L" in r.stderr and (tmp_path / "a.glb").is_file()
    # a rig that places too few of them, and a malformed one: one line each, nothing written
    rig = json.loads((REPO / "data" / "face" / "markers.json").read_text())
    rig["markers"] = {k: rig["markers"][k] for k in ("UL", "LL")}
    (tmp_path / "two.json").write_text(json.dumps(rig))
    (tmp_path / "bad.json").write_text(json.dumps({"format": rig["format"],
                                                   "version": rig["version"],
                                                   "markers": {"UL": {"triangle": [1]}}}))
    for name, why in (("two.json", "only 2 of the model's markers"),
                      ("bad.json", "malformed marker correspondences")):
        r = run("animate", audio, "--model", model_dir, "--labels", labels, "--rig",
                tmp_path / name, "-o", tmp_path / f"{name}.mp4")
        assert r.returncode == 1 and why in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and name in r.stderr
        assert not (tmp_path / f"{name}.mp4").exists()


def test_phone_source_order_and_other_phone_sets(tmp_path, monkeypatch):
    """Where animate's phones come from, with a model whose phone set is not the maps'."""
    from types import SimpleNamespace

    import talkface.app.animate as animate
    from talkface.errors import ParameterError

    y, sr = np.zeros(16000), 16000
    lpcc = np.zeros((120, 15))
    loop = [("aa", 0, 120)]
    monkeypatch.setattr(animate, "recognize_loop", lambda model, lpcc, adapt="none": loop)
    other = SimpleNamespace(phones=["aa", "b", "sil"])  # not German SAMPA: no shipped map fits
    kw = dict(audio_path=tmp_path / "x.wav")
    # auto: English speech, but pocketsphinx's phones cannot be put onto this set -> the loop
    assert animate.phone_source(other, y, sr, lpcc, **kw) == (loop, "recognised", "")
    with pytest.raises(ParameterError, match="--phones loop"):
        animate.phone_source(other, y, sr, lpcc, phones="pocketsphinx", **kw)
    with pytest.raises(ParameterError, match="not both"):
        animate.phone_source(other, y, sr, lpcc, labels_path=tmp_path / "l.lab", text="a", **kw)
    with pytest.raises(ParameterError, match="expected one of"):
        animate.phone_source(other, y, sr, lpcc, phones="htk", **kw)
    # a label file beside the audio wins over recognition, and --recognize skips it
    (tmp_path / "x.lab").write_text("0 5000000 b\n5000000 10000000 aa\n")
    segs, source, used = animate.phone_source(other, y, sr, lpcc, **kw)
    assert source == str(tmp_path / "x.lab") and [p for p, _, _ in segs] == ["b", "aa"]
    assert animate.phone_source(other, y, sr, lpcc, recognize=True, **kw)[1] == "recognised"
