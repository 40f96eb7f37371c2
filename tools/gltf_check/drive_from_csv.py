"""Drive an ARKit-rigged character in Blender from a Live Link Face CSV (talkface --arkit).

Inside Blender, with the character open::

    blender -b character.blend --python drive_from_csv.py -- FACE.csv [OBJECT] [--save OUT.blend]

or with bpy as a module (``/tmp/bpyvenv/bin/python drive_from_csv.py -- FACE.csv --import
FACE.glb``: the glb's mesh is the character; its own animation is dropped first). Every
column of the CSV whose name matches a shape key of the object (``JawOpen`` matches a key
``JawOpen`` or ``jawOpen``) gets one keyframe per row, LINEAR, at the scene's frame rate set to
the CSV's (read from the timecodes; 60 by default). Then it checks what it did: at every row's
frame the shape-key values Blender evaluates equal the CSV's, and it prints how many of the 52
ARKit columns found a key. Exit status 1 on a failed check. Written for Blender 4.2.
"""

from __future__ import annotations

import csv
import os
import sys

ROTATIONS = {"HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
             "RightEyeYaw", "RightEyePitch", "RightEyeRoll"}


def read_live_link_csv(path: str) -> tuple[list[str], list[list[float]], float]:
    """Shape columns, their rows, and the frame rate the timecodes count in."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    if header[:2] != ["Timecode", "BlendShapeCount"] and header[:2] != ["Timecode",
                                                                        "BlendshapeCount"]:
        raise SystemExit(f"{path}: not a Live Link Face CSV (header {header[:2]})")
    cols = [i for i, h in enumerate(header[2:], 2) if h not in ROTATIONS]
    values = [[float(r[i]) for i in cols] for r in rows[1:]]
    # the largest frame number within a second + 1 is the rate (FF of HH:MM:SS:FF.sss)
    ff = [int(r[0].split(":")[3].split(".")[0]) for r in rows[1:]]
    rate = float(max(ff) + 1) if len(rows) > 61 else 60.0
    return [header[i] for i in cols], values, rate


def main(argv: list[str]) -> int:
    import bpy

    save = None
    if "--save" in argv:
        i = argv.index("--save")
        save = argv[i + 1]
        del argv[i:i + 2]
    if "--import" in argv:
        i = argv.index("--import")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.import_scene.gltf(filepath=argv[i + 1])
        del argv[i:i + 2]
    names, values, rate = read_live_link_csv(argv[0])
    objs = [o for o in bpy.data.objects if o.type == "MESH" and o.data.shape_keys]
    if len(argv) > 1:
        objs = [o for o in objs if o.name == argv[1]]
    if not objs:
        raise SystemExit("no mesh object with shape keys" + (f" named {argv[1]!r}"
                                                            if len(argv) > 1 else ""))
    obj = objs[0]
    keys = obj.data.shape_keys
    keys.animation_data_clear()  # the character's own animation, if any, gives way
    blocks = keys.key_blocks
    matched = {}
    for j, name in enumerate(names):
        for cand in (name, name[:1].lower() + name[1:]):
            if cand in blocks:
                matched[j] = blocks[cand]
                break
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = round(rate), round(rate) / rate
    for j, kb in matched.items():
        kb.slider_min, kb.slider_max = 0.0, 1.0
        for n, row in enumerate(values):
            kb.value = row[j]
            kb.keyframe_insert("value", frame=n)
    for fc in keys.animation_data.action.fcurves:
        for kp in fc.keyframe_points:
            kp.interpolation = "LINEAR"
    scene.frame_start, scene.frame_end = 0, len(values) - 1
    worst = 0.0
    for n, row in enumerate(values):
        scene.frame_set(n)
        for j, kb in matched.items():
            worst = max(worst, abs(kb.value - row[j]))
    print(f"object {obj.name!r}: {len(matched)} of {len(names)} CSV shapes found a shape key; "
          f"{len(values)} rows keyed at {rate:g} fps; largest |key - CSV| {worst:.2e}")
    missing = [names[j] for j in range(len(names)) if j not in matched]
    if missing:
        print("no shape key for: " + " ".join(missing))
    if save:
        bpy.ops.wm.save_as_mainfile(filepath=save)
    return 0 if worst < 1e-6 and matched else 1


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    status = main(argv)
    sys.stdout.flush()
    # bpy 4.2.0 as a module segfaults at interpreter exit after using the glTF add-on
    os._exit(status)
