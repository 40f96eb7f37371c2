"""Headless rendering of the deformed face, and MP4 video with the speech.

Rendering uses moderngl on an EGL context, which on a machine without a GPU is Mesa's llvmpipe
software rasteriser (Debian packages ``libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1``). If no
EGL context can be created, a matplotlib ``plot_trisurf`` renderer with per-vertex Gouraud
shading takes over (slower, visible facet seams) and a warning says so.

The picture: a fixed perspective camera on the +Z axis looking at the neutral face's centre,
framed from the neutral mesh (so the view never follows the motion), a key light from the
upper left, a fill light from the right and a little ambient; Blinn-Phong, smooth-shaded with
vertex normals recomputed for every frame; back faces (inside the mouth and the eye sockets)
are drawn dark red.

Video: 120 Hz trajectories become 30 fps by sampling the trajectory at each video frame's time
(frame i shows sample round(i * 120 / 30)), not by averaging, so that short lip closures stay
closed on screen. The video has ceil(duration * fps) frames, so its duration matches the speech
within one frame. Raw RGB frames are piped to the ffmpeg binary of ``imageio-ffmpeg`` (H.264,
yuv420p, AAC 160 kb/s) writing a temporary file that is renamed on success.

Public API
----------
Renderer          an offscreen renderer for one face topology: ``render(vertices) -> (H, W, 3)``
vertex_colours    per-vertex colours of the face model's parts (for exports)
render_png        one mesh to a PNG file
video_frame_indices  which 120 Hz samples the 30 fps frames show
write_mp4         frames (N, H, W, 3) or an iterable + speech -> MP4
render_video      mesh trajectory (T, V, 3) [+ a second one side by side] + speech -> MP4
frame_source      check an array of frames, or a lazy source of them
probe_media       streams and durations of a media file (parsed from ``ffmpeg -i``)
camera_matrices   the fixed camera that frames the neutral mesh
edge_fade         how far each vertex fades into the background near the mesh's cut edges

Modules: ``renderer`` (Renderer, render_png), ``shaders`` (GLSL), ``camera``, ``colours``
(part colours, mouth shadow, eyes, edge fade), ``media`` (ffmpeg: write_mp4, probe_media),
``video`` (render_video, frame timing).
"""

from talkface.synthesis.render.camera import FOV_DEG, camera_matrices
from talkface.synthesis.render.colours import (
    BACKGROUND,
    EDGE_FADE_MM,
    EYE_PART,
    INSIDE,
    IRIS,
    IRIS_ANGLE,
    MARKER_COLOUR,
    PART_COLOURS,
    PUPIL_ANGLE,
    SKIN,
    edge_fade,
    vertex_colours,
)
from talkface.synthesis.render.media import DEFAULT_FPS, probe_media, write_mp4
from talkface.synthesis.render.renderer import DEFAULT_SIZE, Renderer, render_png
from talkface.synthesis.render.video import (
    NORMALS_BLOCK,
    FrameSource,
    frame_source,
    render_video,
    video_frame_indices,
)

__all__ = [
    "BACKGROUND",
    "DEFAULT_FPS",
    "DEFAULT_SIZE",
    "EDGE_FADE_MM",
    "EYE_PART",
    "FrameSource",
    "FOV_DEG",
    "INSIDE",
    "IRIS",
    "IRIS_ANGLE",
    "MARKER_COLOUR",
    "NORMALS_BLOCK",
    "PART_COLOURS",
    "PUPIL_ANGLE",
    "Renderer",
    "SKIN",
    "camera_matrices",
    "edge_fade",
    "frame_source",
    "probe_media",
    "render_png",
    "render_video",
    "vertex_colours",
    "video_frame_indices",
    "write_mp4",
]
