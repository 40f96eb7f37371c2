"""Synthesis: markers to a moving face (Sec. 2.3-2.4) and the files that show it.

Face stage (import the submodules; this package imports nothing heavy on its own):

mesh     load_face_mesh, load_face_rig, markers_to_keypoints, vertex_normals, rigid_fits
deform   deform (Eq. 3-5), rbf_weights (Eq. 4), rbf_sigma_squared (Eq. 5)
render   Renderer, render_png, render_video, write_mp4, probe_media (moderngl + EGL, ffmpeg)
export   write_markers_c3d, write_markers_csv, write_glb, pca_morph_targets

Typical use::

    mesh, rig = load_face_mesh(), load_face_rig()
    keys0, keys = markers_to_keypoints(markers, labels, neutral, rig, mesh)
    frames = deform(mesh.vertices, keys0, keys, kernel="euclidean")   # (T, V, 3)
    render_video("out.mp4", frames, mesh.faces, audio="speech.wav", neutral=mesh.vertices)
"""
