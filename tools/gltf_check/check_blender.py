"""Import a talkface .glb with Blender's glTF importer and check the animated shape keys.

Runs with bpy as a module (``/tmp/bpyvenv/bin/python check_blender.py FILE.glb``) or inside
Blender (``blender -b --python check_blender.py -- FILE.glb``). Checks one mesh object, its
vertex count, the shape keys (Basis + K, named from mesh.extras.targetNames), the action with
one fcurve per key, the frame range; then evaluates the deformed mesh (depsgraph) at a few
frames and compares it with :func:`reference`, computed from the file alone with pygltflib.
Exit status 1 on a failed check.

``python check_blender.py --reference FILE.glb T...`` (no bpy needed, only numpy and
pygltflib) prints the reference as JSON: the weights of the "speech" animation at the times T
(LINEAR, clamped to the sampler's range) and the morphed positions base + sum_k w_k target_k
(glTF frame, metres, float64). check_three.mjs uses it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys

import numpy as np

COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
             5125: np.uint32, 5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_glb(path: str) -> dict:
    """Base positions (V, 3), targets (K, V, 3), names, key times (N,), weights (N, K),
    COLOR_0 (V, 3 or 4) or None."""
    import pygltflib

    doc = pygltflib.GLTF2().load(path)
    blob = doc.binary_blob()

    def accessor(i: int) -> np.ndarray:
        a = doc.accessors[i]
        view = doc.bufferViews[a.bufferView]
        dtype, n = np.dtype(COMPONENT[a.componentType]), WIDTH[a.type]
        assert view.byteStride in (None, dtype.itemsize * n), "interleaved views not handled"
        assert a.sparse is None, "sparse accessors not handled"
        arr = np.frombuffer(blob, dtype, a.count * n, view.byteOffset + (a.byteOffset or 0))
        return arr.reshape(a.count, n) if n > 1 else arr

    assert len(doc.meshes) == 1 and len(doc.meshes[0].primitives) == 1
    mesh = doc.meshes[0]
    prim = mesh.primitives[0]
    base = accessor(prim.attributes.POSITION).astype(np.float64)
    targets = np.stack([accessor(t["POSITION"]) for t in prim.targets]).astype(np.float64)
    anim = next(a for a in doc.animations if a.name == "speech")
    assert len(anim.channels) == 1 and anim.channels[0].target.path == "weights"
    sampler = anim.samplers[anim.channels[0].sampler]
    assert sampler.interpolation == "LINEAR"
    times = accessor(sampler.input).astype(np.float64)
    weights = accessor(sampler.output).astype(np.float64).reshape(len(times), len(targets))
    colours = prim.attributes.COLOR_0
    if colours is not None:
        assert doc.accessors[colours].componentType == 5126, \
            "normalized integer colours not handled"
        colours = accessor(colours).astype(np.float64)
    return {"base": base, "targets": targets, "names": (mesh.extras or {}).get("targetNames"),
            "indices": accessor(prim.indices), "times": times, "weights": weights,
            "colours": colours}


def reference(glb: dict, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Weights (K,) and morphed positions (V, 3) at time t, glTF frame, metres."""
    tt = min(max(t, glb["times"][0]), glb["times"][-1])
    w = np.array([np.interp(tt, glb["times"], col) for col in glb["weights"].T])
    return w, glb["base"] + np.tensordot(w, glb["targets"], axes=1)


def main_reference(path: str, times: list[float]) -> None:
    glb = read_glb(path)
    out = {"vertices": len(glb["base"]), "targets": len(glb["targets"]), "names": glb["names"],
           "duration": float(glb["times"][-1]), "times": glb["times"].tolist(),
           "colours": None if glb["colours"] is None else glb["colours"].ravel().tolist(),
           "samples": []}
    for t in times:
        w, p = reference(glb, t)
        out["samples"].append({"t": t, "weights": w.tolist(), "positions": p.ravel().tolist()})
    json.dump(out, sys.stdout)


class _Warnings(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[str] = []

    def emit(self, record):
        self.records.append(f"{record.levelname} {record.name}: {record.getMessage()}")


def main_blender(path: str) -> int:
    import bpy

    failed = []

    def check(ok: bool, what: str) -> None:
        print(("ok    " if ok else "FAIL  ") + what)
        if not ok:
            failed.append(what)

    print("Blender", bpy.app.version_string)
    glb = read_glb(path)
    v = len(glb["base"])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    warnings = _Warnings()
    logging.getLogger().addHandler(warnings)
    result = bpy.ops.import_scene.gltf(filepath=path)
    logging.getLogger().removeHandler(warnings)
    check(result == {"FINISHED"}, f"import_scene.gltf: {result}")
    print(f"importer warnings (logging): {len(warnings.records)}")
    for line in warnings.records:
        print("  " + line)

    scene = bpy.context.scene
    meshes = [o for o in scene.objects if o.type == "MESH"]
    check(len(meshes) == 1, f"mesh objects: {[o.name for o in meshes]}")
    obj = meshes[0]
    me = obj.data
    check(len(me.vertices) == v, f"vertices: {len(me.vertices)} (file {v})")
    check(len(me.polygons) == len(glb["indices"]) // 3,
          f"faces: {len(me.polygons)} (file {len(glb['indices']) // 3})")
    keys = me.shape_keys.key_blocks if me.shape_keys else []
    names = [kb.name for kb in keys]
    check(names == ["Basis"] + list(glb["names"] or []), f"shape keys: {len(names)} {names}")
    check(all(kb.relative_key == keys[0] for kb in keys[1:]), "shape keys relative to Basis")
    ranges = sorted({(kb.slider_min, kb.slider_max) for kb in keys[1:]})
    lo, hi = glb["weights"].min(), glb["weights"].max()
    check(all(a <= lo and hi <= b for a, b in ranges),
          f"slider ranges (slider_min {ranges[0][0]:.3f}..{ranges[-1][0]:.3f}, slider_max "
          f"{min(b for _, b in ranges):.3f}..{max(b for _, b in ranges):.3f}) hold the "
          f"animated weights [{lo:.3f}, {hi:.3f}]")

    ad = me.shape_keys.animation_data if me.shape_keys else None
    action = ad.action if ad else None
    check(action is not None, f"shape key action: {action.name if action else None}")
    if action is None:
        return 1
    curves = {fc.data_path: fc for fc in action.fcurves}
    expected = [f'key_blocks["{n}"].value' for n in names[1:]]
    check(sorted(curves) == sorted(expected), f"fcurves: {len(curves)} on shape key values")
    npts = sorted({len(fc.keyframe_points) for fc in curves.values()})
    interp = sorted({kp.interpolation for fc in curves.values() for kp in fc.keyframe_points})
    check(npts == [len(glb["times"])], f"keyframes per fcurve: {npts} (file {len(glb['times'])})")
    print(f"      keyframe interpolation: {interp}")
    fps = scene.render.fps / scene.render.fps_base
    f0, f1 = action.frame_range
    print(f"      fps {fps:g}, action frame_range {f0:g}..{f1:g}, "
          f"scene frames {scene.frame_start}..{scene.frame_end}")
    # key i of the file sits at frame times[i] * fps (+ an offset, if the importer adds one)
    first = min(kp.co[0] for fc in curves.values() for kp in fc.keyframe_points)
    check(abs((f1 - f0) - glb["times"][-1] * fps) < 1e-3,
          f"action length {(f1 - f0) / fps:.4f} s (file {glb['times'][-1]:.4f} s)")

    print(f"      last key at frame {f1:g} = {f1 / fps:.6f} s, "
          f"interval before it {(glb['times'][-1] - glb['times'][-2]) * fps:g} frames")

    # COLOR_0: the importer makes a BYTE_COLOR attribute on the face corners (8-bit sRGB;
    # .color reads it back as linear, .color_srgb as sRGB)
    if glb["colours"] is not None:
        ca = list(me.color_attributes)
        check(len(ca) == 1, "color attributes: " + ", ".join(
            f"{a.name} ({a.data_type}, {a.domain})" for a in ca))
        c = np.ones((len(glb["colours"]), 4))
        c[:, :glb["colours"].shape[1]] = glb["colours"]
        vi = np.empty(len(me.loops), dtype=np.int64)
        me.loops.foreach_get("vertex_index", vi)
        lin = np.empty(4 * len(me.loops))
        srgb = np.empty(4 * len(me.loops))
        ca[0].data.foreach_get("color", lin)
        ca[0].data.foreach_get("color_srgb", srgb)
        lin, srgb, want = lin.reshape(-1, 4), srgb.reshape(-1, 4), c[vi]

        def to_srgb(x):
            return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.abs(x) ** (1 / 2.4) - 0.055)

        def to_linear(x):
            return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)

        want_srgb = want.copy()
        want_srgb[:, :3] = to_srgb(want[:, :3])
        d_lin, d_srgb = np.abs(lin - want).max(), np.abs(srgb - want_srgb).max()
        byte = np.round(srgb[:, :3] * 255)
        # Blender's float -> sRGB byte goes through a table, not exact rounding: a few bytes
        # land one off the nearest, so allow up to one step
        off = int((byte != np.round(want_srgb[:, :3] * 255)).sum())
        d_back = np.abs(lin[:, :3] - to_linear(byte / 255)).max()
        print(f"      colours: {len(lin)} corners, {len(np.unique(want[:, :3], axis=0))} distinct; "
              f"max |d| linear {d_lin:.2e}, sRGB {d_srgb:.2e} (8-bit step {1 / 255:.2e}); "
              f"{off} of {byte.size} bytes not the nearest")
        on_bytes = np.abs(srgb * 255 - np.round(srgb * 255)).max() < 1e-3
        check(d_srgb < 1 / 255 and d_back < 1e-6 and on_bytes,
              f"colours = the file's as 8-bit sRGB (within one step), .color = their linear value "
              f"(max |d| {d_back:.2e})")
        mat = obj.active_material
        nodes = [n.bl_idname for n in mat.node_tree.nodes] if mat and mat.node_tree else []
        check("ShaderNodeVertexColor" in nodes,
              f"material {mat.name if mat else None} uses the colour attribute: "
              f"{sorted(set(nodes))}")

    # every frame of the action, and a few between frames
    frames = [(f, 0.0) for f in range(math.floor(f0), math.ceil(f1) + 1)]
    frames += [(math.floor(f0 + (f1 - f0) * x), 0.5) for x in (0.25, 0.5, 0.75)]

    def deformed(frame: int, sub: float) -> tuple[float, float, np.ndarray]:
        """Blender's weights and deformed mesh at a frame, with the reference's."""
        scene.frame_set(frame, subframe=sub)
        t = (frame + sub - first) / fps
        ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        tm = ev.to_mesh()
        co = np.empty(3 * len(tm.vertices))
        tm.vertices.foreach_get("co", co)
        ev.to_mesh_clear()
        mw = np.array(obj.matrix_world)
        co = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
        # back to the glTF frame: Blender (x, y, z) = glTF (x, -z, y)
        got = np.stack([co[:, 0], co[:, 2], -co[:, 1]], axis=1)
        w_ref, p_ref = reference(glb, t)
        w_bl = np.array([kb.value for kb in keys[1:]])
        if got.shape != p_ref.shape:
            return np.inf, np.inf, got
        return np.abs(w_bl - w_ref).max(), np.abs(got - p_ref).max(), got

    def compare(label: str) -> float:
        res = [(f, s) + deformed(f, s)[:2] for f, s in frames]
        dw = max(r[2] for r in res)
        f, s, _, dp = max(res, key=lambda r: r[3])
        print(f"      {label}: {len(res)} frames, max |dw| {dw:.2e}, max |dp| {dp:.2e} m "
              f"(at frame {f + s:g})")
        return dp

    motion = max(np.abs(reference(glb, t)[1] - glb["base"]).max() for t in glb["times"])
    print(f"      largest displacement from the base in the file: {motion * 1e3:.2f} mm")
    as_imported = compare("as imported")
    check(as_imported < 1e-6, f"deformed mesh vs pygltflib, as imported: {as_imported:.2e} m")
    if as_imported >= 1e-6 and lo < min(a for a, _ in ranges):
        print("      (the importer clamps each shape key to [min(0, first key), max(1, first "
              "key)]:\n       glTF-Blender-IO sets slider_min/max from coords[1:2], the first "
              "keyframe only,\n       and Blender clamps key_block.value to the slider range)")
    # the same with each slider range widened to the fcurve's values: isolates the rest
    for kb in keys[1:]:
        vals = [kp.co[1] for kp in curves[f'key_blocks["{kb.name}"].value'].keyframe_points]
        kb.slider_min, kb.slider_max = min(kb.slider_min, min(vals)), max(kb.slider_max, max(vals))
    widened = compare("slider ranges widened")
    check(widened < 1e-6, f"deformed mesh vs pygltflib, sliders widened: {widened:.2e} m")
    print("FAILED: " + "; ".join(failed) if failed else "all checks passed")
    return 1 if failed else 0


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if argv and argv[0] == "--reference":
        main_reference(argv[1], [float(x) for x in argv[2:]])
    else:
        status = main_blender(argv[0] if argv else "/tmp/glbcheck/utt0313.glb")
        # bpy 4.2.0 as a module segfaults at interpreter exit once the glTF add-on has run
        # (any file, import or export): leave without the teardown, keeping the exit status
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
