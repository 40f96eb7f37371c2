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
"""

from __future__ import annotations

import logging
import math
import re
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from talkface.errors import DataError, ParameterError, TalkfaceError
from talkface.io import atomic_output
from talkface.synthesis.mesh import vertex_normals

log = logging.getLogger(__name__)

DEFAULT_SIZE = 512
DEFAULT_FPS = 30.0
MARKER_RATE = 120.0
SKIN = (0.86, 0.67, 0.56)
INSIDE = (0.35, 0.08, 0.08)
#: colour per ``FaceMesh.part``: skin, mouth cavity, upper teeth, lower teeth, tongue, eyes
#: (the eyes' iris and pupil are drawn by the fragment shader from the eye direction)
PART_COLOURS = np.array([SKIN, (0.42, 0.12, 0.12), (0.92, 0.90, 0.83), (0.92, 0.90, 0.83),
                         (0.72, 0.33, 0.33), (0.94, 0.94, 0.92)])
EYE_PART = 5
IRIS = (0.30, 0.20, 0.12)
#: video frames whose vertex normals are computed together
NORMALS_BLOCK = 64
#: the skin fades into the background over this distance from the mesh's cut edges
EDGE_FADE_MM = 12.0
#: iris and pupil radii as the angle (radians) from the eye's forward axis
IRIS_ANGLE, PUPIL_ANGLE = 0.42, 0.17
BACKGROUND = (0.16, 0.17, 0.20)
MARKER_COLOUR = (0.1, 0.45, 1.0)
FOV_DEG = 20.0

_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
uniform mat4 model_view;
uniform float point_size;
in vec3 in_pos;
in vec3 in_normal;
in vec4 in_colour;
in vec4 in_eye;
out vec3 v_normal;
out vec3 v_pos;
out vec4 v_colour;
out vec4 v_eye;
void main() {
    vec4 p = model_view * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_colour = in_colour;
    v_eye = in_eye;
    v_normal = mat3(model_view) * in_normal;
    gl_Position = mvp * vec4(in_pos, 1.0);
    gl_PointSize = point_size;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 inside;
uniform vec3 flat_colour;
uniform bool use_flat;
uniform vec3 iris;
uniform vec2 eye_angles;
uniform vec3 background;
in vec3 v_normal;
in vec3 v_pos;
in vec4 v_colour;
in vec4 v_eye;
out vec4 f_colour;
void main() {
    if (use_flat) { f_colour = vec4(flat_colour, 1.0); return; }
    vec3 n = normalize(v_normal);
    vec3 base = v_colour.rgb;
    if (v_eye.w > 0.5) {  // an eyeball: iris and pupil around its forward axis
        float a = acos(clamp(normalize(v_eye.xyz).z, -1.0, 1.0));
        if (a < eye_angles.y) base = vec3(0.03);
        else if (a < eye_angles.x) base = iris;
    }
    if (!gl_FrontFacing) { n = -n; base = inside; }
    vec3 view = normalize(-v_pos);
    vec3 key = normalize(vec3(-0.45, 0.55, 0.70));
    vec3 fill = normalize(vec3(0.60, -0.10, 0.80));
    float diff = 0.75 * max(dot(n, key), 0.0) + 0.30 * max(dot(n, fill), 0.0);
    float spec = pow(max(dot(n, normalize(key + view)), 0.0), 24.0);
    vec3 c = base * (0.18 + diff) + vec3(0.10) * spec;
    // v_colour.a: how far the mesh's cut edge fades into the background
    f_colour = vec4(mix(pow(clamp(c, 0.0, 1.0), vec3(1.0 / 1.2)), background, v_colour.a), 1.0);
}
"""


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    f = target - eye
    f = f / np.linalg.norm(f)
    s = np.cross(f, up)
    s = s / np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _perspective(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(math.radians(fov_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def camera_matrices(
    neutral: np.ndarray, width: int, height: int, margin: float = 1.08
) -> tuple[np.ndarray, np.ndarray]:
    """Model-view and projection for a camera on +Z that frames the neutral mesh (V, 3)."""
    lo, hi = neutral.min(0), neutral.max(0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * max((hi[1] - lo[1]), (hi[0] - lo[0]) * height / width) * margin
    dist = half / math.tan(math.radians(FOV_DEG) / 2) + (hi[2] - centre[2])
    eye = centre + np.array([0.0, 0.0, dist])
    view = _look_at(eye, centre, np.array([0.0, 1.0, 0.0]))
    proj = _perspective(FOV_DEG, width / height, dist * 0.3, dist * 3.0)
    return view, proj


class Renderer:
    """Offscreen renderer for one triangle topology.

    Parameters
    ----------
    faces : ndarray of shape (F, 3)
    neutral : ndarray of shape (V, 3)
        Frames the fixed camera.
    width, height : int
        Image size in pixels (512 x 512 by default).
    backend : {"auto", "egl", "matplotlib"}
        "auto" tries moderngl + EGL and falls back to matplotlib with a warning.
    part : ndarray of shape (V,), optional
        ``FaceMesh.part``: colours the mouth cavity, teeth, tongue and eyes, and frames the
        camera on the skin alone. Default: all skin.
    edge_fade_mm : float
        The skin fades into the background over this distance (along the surface) from the
        mesh's cut edges, so that the zig-zag of the cut along the hair line and the neck
        does not show; 0 draws the edges hard.
    samples : int
        Multisample anti-aliasing (EGL only; 0 disables).

    Examples
    --------
    >>> with Renderer(mesh.faces, mesh.vertices) as r:  # doctest: +SKIP
    ...     image = r.render(mesh.vertices)               # (512, 512, 3) uint8
    """

    def __init__(self, faces: np.ndarray, neutral: np.ndarray, *, width: int = DEFAULT_SIZE,
                 height: int = DEFAULT_SIZE, backend: str = "auto", samples: int = 4,
                 part: np.ndarray | None = None,
                 edge_fade_mm: float = EDGE_FADE_MM) -> None:
        if width < 16 or height < 16:
            raise ParameterError(f"width, height: expected >= 16 pixels, got {width}x{height}")
        if backend not in ("auto", "egl", "matplotlib"):
            raise ParameterError(f"backend: expected auto, egl or matplotlib, got {backend!r}")
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.width, self.height = int(width), int(height)
        neutral = np.asarray(neutral, float)
        part = np.zeros(len(neutral), np.int8) if part is None else np.asarray(part)
        if part.shape != (len(neutral),):
            raise ParameterError(f"part: expected shape ({len(neutral)},), got {part.shape}")
        self.colours = PART_COLOURS[part] * _mouth_shadow(neutral, part)[:, None]
        self.eye = _eye_directions(neutral, part)
        self.fade = edge_fade(neutral, self.faces, part, edge_fade_mm)
        self._baked = vertex_colours(neutral, part)
        self.view, self.proj = camera_matrices(neutral[part <= 1], width, height)
        self._ctx = None
        self.backend = "matplotlib"
        if backend in ("auto", "egl"):
            try:
                self._init_gl(samples)
                self.backend = "egl"
            except Exception as exc:  # moderngl raises plain Exception when EGL is missing
                if backend == "egl":
                    raise TalkfaceError(f"EGL rendering is unavailable: {exc}") from exc
                log.warning("EGL rendering unavailable (%s); falling back to matplotlib", exc)

    def _init_gl(self, samples: int) -> None:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl")
        self._ctx = ctx
        self._prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self._prog["mvp"].write((self.proj @ self.view).T.astype("f4").tobytes())
        self._prog["model_view"].write(self.view.T.astype("f4").tobytes())
        self._prog["inside"].value = INSIDE
        self._prog["iris"].value = IRIS
        self._prog["eye_angles"].value = (IRIS_ANGLE, PUPIL_ANGLE)
        n_v = len(self.colours)
        self._vbo = ctx.buffer(reserve=n_v * 24)
        self._prog["background"].value = BACKGROUND
        self._cbo = ctx.buffer(np.hstack([self.colours, self.fade[:, None], self.eye])
                               .astype("f4").tobytes())
        self._ibo = ctx.buffer(self.faces.tobytes())
        self._vao = ctx.vertex_array(
            self._prog, [(self._vbo, "3f 3f", "in_pos", "in_normal"),
                         (self._cbo, "4f 4f", "in_colour", "in_eye")],
            index_buffer=self._ibo)
        self._pbo = ctx.buffer(reserve=1)
        self._pvao = None
        size = (self.width, self.height)
        self._fbo = ctx.simple_framebuffer(size, components=3)
        self._msfbo = None
        if samples > 0:
            try:
                self._msfbo = ctx.framebuffer(
                    color_attachments=[ctx.renderbuffer(size, 3, samples=samples)],
                    depth_attachment=ctx.depth_renderbuffer(size, samples=samples))
            except Exception:  # no multisampling on this driver: render aliased
                self._msfbo = None
        if self._msfbo is None:
            self._fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 3)],
                                        depth_attachment=ctx.depth_renderbuffer(size))

    def close(self) -> None:
        """Release the GL context."""
        if self._ctx is not None:
            self._ctx.release()
            self._ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, vertices: np.ndarray, normals: np.ndarray | None = None,
               points: np.ndarray | None = None) -> np.ndarray:
        """Render one mesh: (V, 3) -> (H, W, 3) uint8, row 0 at the top.

        Parameters
        ----------
        vertices : ndarray of shape (V, 3)
        normals : ndarray of shape (V, 3), optional
            Recomputed from the faces when not given.
        points : ndarray of shape (P, 3), optional
            Drawn on top as dots (e.g. key points or recorded markers).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if normals is None:
            normals = vertex_normals(vertices, self.faces)
        if self.backend == "matplotlib":
            return _render_matplotlib(vertices, normals, self.faces, self.view, self.proj,
                                      self.width, self.height, points, self._baked,
                                      self.fade)
        import moderngl

        ctx = self._ctx
        target = self._msfbo if self._msfbo is not None else self._fbo
        target.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.enable(moderngl.PROGRAM_POINT_SIZE)
        target.clear(*BACKGROUND, 1.0)
        self._vbo.write(np.hstack([vertices, normals]).astype("f4").tobytes())
        self._prog["use_flat"].value = False
        self._prog["point_size"].value = 1.0
        self._vao.render(moderngl.TRIANGLES)
        if points is not None and len(points):
            self._draw_points(np.asarray(points, dtype=np.float64))
        if self._msfbo is not None:
            ctx.copy_framebuffer(self._fbo, self._msfbo)
        raw = self._fbo.read(components=3, alignment=1)
        image = np.frombuffer(raw, dtype=np.uint8).reshape(self.height, self.width, 3)
        return image[::-1].copy()

    def _draw_points(self, points: np.ndarray) -> None:
        import moderngl

        data = np.hstack([points, np.zeros_like(points)]).astype("f4")
        # points are pulled 3 mm towards the camera so the face does not hide them
        data[:, 2] += 3.0
        if self._pbo.size != data.nbytes:
            self._pbo.release()
            self._pbo = self._ctx.buffer(reserve=data.nbytes)
            self._pcbo = self._ctx.buffer(np.zeros((len(data), 8), "f4").tobytes())
            self._pvao = self._ctx.vertex_array(
                self._prog, [(self._pbo, "3f 3f", "in_pos", "in_normal"),
                             (self._pcbo, "4f 4f", "in_colour", "in_eye")])
        self._pbo.write(data.tobytes())
        self._prog["use_flat"].value = True
        self._prog["flat_colour"].value = MARKER_COLOUR
        self._prog["point_size"].value = max(3.0, self.height / 100)
        self._pvao.render(moderngl.POINTS)


def edge_fade(neutral: np.ndarray, faces: np.ndarray, part: np.ndarray,
              distance_mm: float = EDGE_FADE_MM) -> np.ndarray:
    """(V,) in [0, 1]: 1 on the skin's boundary (where the face mesh was cut out of a head),
    falling smoothly to 0 at ``distance_mm`` along the surface; 0 on the inner parts."""
    from scipy.sparse.csgraph import dijkstra

    from talkface.synthesis.geodesic import surface_graph

    out = np.zeros(len(neutral))
    if distance_mm <= 0:
        return out
    skin_faces = faces[(part[faces] <= 1).all(axis=1)]
    e = np.sort(np.concatenate([skin_faces[:, [0, 1]], skin_faces[:, [1, 2]],
                                skin_faces[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    boundary = np.unique(edges[count == 1])
    if boundary.size == 0:  # a closed surface has no cut edge
        return out
    # plain edge paths: precision does not matter for a fade, the speed of building does
    d = dijkstra(surface_graph(neutral, skin_faces, rings=1), directed=False,
                 indices=boundary, min_only=True, limit=distance_mm)
    x = np.clip(1.0 - d / distance_mm, 0.0, 1.0)
    out[:] = x * x * (3 - 2 * x)  # smoothstep
    out[part > 1] = 0.0
    return out


def vertex_colours(neutral: np.ndarray, part: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex linear RGB (V, 3) of the face model for tools that take vertex colours
    (the glTF export, the matplotlib fallback): the part colours, the mouth's shadow, and the
    iris and pupil painted on the eyeball vertices (the EGL renderer draws those per pixel)."""
    neutral = np.asarray(neutral, dtype=np.float64)
    part = np.zeros(len(neutral), np.int8) if part is None else np.asarray(part)
    out = PART_COLOURS[part] * _mouth_shadow(neutral, part)[:, None]
    eye = _eye_directions(neutral, part)
    on = eye[:, 3] > 0.5
    angle = np.arccos(np.clip(eye[on, 2], -1.0, 1.0))
    out[on] = np.where((angle < PUPIL_ANGLE)[:, None], 0.03,
                       np.where((angle < IRIS_ANGLE)[:, None], IRIS, out[on]))
    return out


def _mouth_shadow(neutral: np.ndarray, part: np.ndarray) -> np.ndarray:
    """(V,) a darkening of the mouth's inside with depth behind the front of the teeth, a
    cheap stand-in for the shadow the lips cast (lit like the outer skin, the inside of an
    open mouth looks lit from within): 1 at the front teeth, 0.25 from 20 mm further back."""
    out = np.ones(len(neutral))
    inner = (part >= 1) & (part <= 4)
    if inner.any():
        front = neutral[part == 2, 2].max() if (part == 2).any() else neutral[inner, 2].max()
        out[inner] = np.clip(1.0 - (front - neutral[inner, 2]) / 20.0 * 0.75, 0.25, 1.0)
    return out


def _eye_directions(neutral: np.ndarray, part: np.ndarray) -> np.ndarray:
    """(V, 4): for eyeball vertices the unit direction from their eyeball's centre and 1,
    else zeros. The eyeballs are told apart by the side of the face (x > 0 is the left)."""
    out = np.zeros((len(neutral), 4))
    for side in (neutral[:, 0] > 0, neutral[:, 0] <= 0):
        eye = (part == EYE_PART) & side
        if eye.any():
            d = neutral[eye] - neutral[eye].mean(0)
            out[eye, :3] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            out[eye, 3] = 1.0
    return out


def _render_matplotlib(vertices, normals, faces, view, proj, width, height, points=None,
                       colours=None, fade=None):
    """Fallback: project with the same camera and draw Gouraud-shaded triangles, far to near."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    homog = np.hstack([vertices, np.ones((len(vertices), 1))])
    eye = homog @ view.T
    clip = eye @ proj.T
    ndc = clip[:, :3] / clip[:, 3:4]
    n_eye = normals @ view[:3, :3].T
    key = np.array([-0.45, 0.55, 0.70])
    key /= np.linalg.norm(key)
    shade = np.clip(0.18 + 0.75 * np.clip(n_eye @ key, 0, None), 0, 1)
    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.axis("off")
    fig.patch.set_facecolor(BACKGROUND)
    tri_eye_z = eye[faces, 2].mean(1)
    e1 = ndc[faces[:, 1], :2] - ndc[faces[:, 0], :2]
    e2 = ndc[faces[:, 2], :2] - ndc[faces[:, 0], :2]
    front = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0  # counter-clockwise on screen
    order = np.argsort(tri_eye_z)
    f = faces[order[front[order]]]
    # triangles are drawn in the order given: far to near is a painter's algorithm; one
    # colour per triangle (its corners' mean), shaded flat by its corners' mean light
    if colours is None:
        colours = np.broadcast_to(np.asarray(SKIN), (len(vertices), 3))
    rgb = np.clip(colours[f].mean(1) * shade[f].mean(1)[:, None], 0, 1)
    if fade is not None:
        a = fade[f].mean(1)[:, None]
        rgb = (1 - a) * rgb + a * np.asarray(BACKGROUND)
    ax.tripcolor(ndc[:, 0], ndc[:, 1], triangles=f, facecolors=np.arange(len(f), dtype=float),
                 cmap=_listed(rgb), vmin=-0.5, vmax=len(f) - 0.5, shading="flat")
    if points is not None and len(points):
        ph = np.hstack([points, np.ones((len(points), 1))]) @ (proj @ view).T
        ax.plot(ph[:, 0] / ph[:, 3], ph[:, 1] / ph[:, 3], "o", color=MARKER_COLOUR, ms=3)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


def _listed(rgb: np.ndarray):
    from matplotlib.colors import ListedColormap

    return ListedColormap(rgb)


def render_png(mesh_vertices: np.ndarray, faces: np.ndarray, path: str | Path, *,
               neutral: np.ndarray | None = None, size: int = DEFAULT_SIZE,
               points: np.ndarray | None = None, backend: str = "auto",
               part: np.ndarray | None = None) -> Path:
    """Render one mesh (V, 3) to a PNG file (written atomically).

    ``neutral`` (V, 3) frames the camera (default: the mesh itself), so frames of one
    animation rendered one by one share a view; ``part`` as in :class:`Renderer`.
    """
    from matplotlib.image import imsave

    with Renderer(faces, mesh_vertices if neutral is None else neutral, width=size,
                  height=size, backend=backend, part=part) as r:
        image = r.render(mesh_vertices, points=points)
    path = Path(path)
    with atomic_output(path, suffix=".png") as tmp:
        imsave(tmp, image, format="png")
    return path


def video_frame_indices(n_samples: int, rate: float = MARKER_RATE,
                        fps: float = DEFAULT_FPS, duration: float | None = None) -> np.ndarray:
    """Trajectory samples shown by each video frame: (N,) int.

    Frame i is at time i / fps and shows the sample nearest to it, round(i * rate / fps),
    clipped to the trajectory; N = ceil(duration * fps) with ``duration`` defaulting to
    ``n_samples / rate``.
    """
    if n_samples < 1:
        raise ParameterError("n_samples: expected at least one trajectory sample")
    if rate <= 0 or fps <= 0:
        raise ParameterError(f"rate, fps: expected > 0, got {rate}, {fps}")
    duration = n_samples / rate if duration is None else float(duration)
    n = max(1, math.ceil(duration * fps - 1e-9))
    return np.minimum(np.round(np.arange(n) * rate / fps).astype(int), n_samples - 1)


def _ffmpeg() -> str:
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise TalkfaceError("video needs imageio-ffmpeg: pip install 'talkface[render]'") from exc
    return imageio_ffmpeg.get_ffmpeg_exe()


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], *, fps: float = DEFAULT_FPS,
              audio: str | Path | None = None, audio_samples: np.ndarray | None = None,
              audio_rate: int | None = None) -> Path:
    """Encode RGB frames (H, W, 3) uint8 and the speech into an MP4 (H.264 + AAC, yuv420p).

    Parameters
    ----------
    path : str or Path
        Written to a temporary name beside it and renamed on success.
    frames : iterable of ndarray of shape (H, W, 3), uint8
        All of one size; H and W must be even (yuv420p).
    fps : float
    audio : str or Path, optional
        A speech file ffmpeg reads (wav, flac, ...).
    audio_samples : ndarray of shape (S,) or (S, C), optional
        Speech as samples instead of a file, with ``audio_rate``.
    """
    if audio is not None and audio_samples is not None:
        raise ParameterError("audio, audio_samples: give one of them, not both")
    path = Path(path)
    it = iter(frames)
    try:
        first = np.asarray(next(it))
    except StopIteration:
        raise ParameterError("frames: expected at least one frame") from None
    if first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise ParameterError(f"frames: expected (H, W, 3) uint8, got {first.shape} {first.dtype}")
    h, w = first.shape[:2]
    if h % 2 or w % 2:
        raise ParameterError(f"frames: H and W must be even for yuv420p, got {w}x{h}")
    with tempfile.TemporaryDirectory() as tmpdir:
        if audio_samples is not None:
            if not audio_rate:
                raise ParameterError("audio_rate: required with audio_samples")
            import soundfile

            audio = Path(tmpdir) / "speech.wav"
            soundfile.write(audio, np.asarray(audio_samples, dtype=np.float32), int(audio_rate))
        with atomic_output(path, suffix=".mp4") as tmp:
            cmd = [_ffmpeg(), "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                   "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-"]
            if audio is not None:
                if not Path(audio).exists():
                    raise DataError(audio, "speech file not found")
                cmd += ["-i", str(audio), "-c:a", "aac", "-b:a", "160k", "-ac", "1"]
            cmd += ["-c:v", "libx264", "-preset", "veryfast", "-crf", "20", "-pix_fmt", "yuv420p",
                    "-movflags", "+faststart", "-f", "mp4", str(tmp)]
            _pipe_frames(cmd, first, it, (h, w))
    return path


def _pipe_frames(cmd: list[str], first: np.ndarray, rest: Iterator[np.ndarray],
                 shape: tuple[int, int]) -> None:
    """Run ffmpeg with raw frames on stdin; a failure raises with ffmpeg's own message."""
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=err)
        try:
            proc.stdin.write(first.tobytes())
            for frame in rest:
                frame = np.asarray(frame)
                if frame.shape[:2] != shape:
                    raise ParameterError(f"frames: all frames must be {shape}, got {frame.shape}")
                proc.stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())
        except BrokenPipeError:
            pass  # ffmpeg died; its exit status and message are reported below
        finally:
            proc.stdin.close()
            code = proc.wait()
        if code != 0:
            err.seek(0)
            msg = err.read().decode(errors="replace").strip().splitlines()
            raise TalkfaceError(f"ffmpeg failed ({code}): {msg[-1] if msg else 'no message'}")


def render_video(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    audio: str | Path | None = None,
    audio_samples: np.ndarray | None = None,
    audio_rate: int | None = None,
    rate: float = MARKER_RATE,
    fps: float = DEFAULT_FPS,
    size: int = DEFAULT_SIZE,
    neutral: np.ndarray | None = None,
    compare: np.ndarray | None = None,
    points: np.ndarray | None = None,
    compare_points: np.ndarray | None = None,
    duration: float | None = None,
    backend: str = "auto",
    part: np.ndarray | None = None,
) -> Path:
    """Render a mesh trajectory into an MP4 with the speech.

    Parameters
    ----------
    path : str or Path
    vertices : ndarray of shape (T, V, 3), or a lazy source (see :func:`frame_source`)
        The animated mesh at ``rate`` Hz (e.g. from :func:`talkface.synthesis.deform.deform`).
    faces : ndarray of shape (F, 3)
    audio, audio_samples, audio_rate
        The speech (see :func:`write_mp4`); its duration sets the video's unless ``duration``.
    rate : float
        Trajectory rate (120 Hz).
    fps : float
        Video frame rate (30).
    size : int
        Height and width of each face panel in pixels.
    neutral : ndarray of shape (V, 3), optional
        Frames the camera; defaults to the first frame.
    compare : ndarray of shape (T2, V, 3) or a lazy source, optional
        A second trajectory (e.g. the mesh driven by the recorded markers) shown on the right.
    points, compare_points : ndarray of shape (T, P, 3), optional
        Dots drawn over the left / right face (key points, recorded markers).
    duration : float, optional
        Video duration in seconds; default: the speech's, else T / rate.
    part : ndarray of shape (V,), optional
        ``FaceMesh.part`` (see :class:`Renderer`).
    """
    vertices = frame_source(vertices, "vertices")
    first = vertices[np.array([0])][0]
    if duration is None:
        duration = _speech_duration(audio, audio_samples, audio_rate)
    idx = video_frame_indices(len(vertices), rate, fps, duration)
    neutral = first if neutral is None else np.asarray(neutral, float)
    if compare is not None:
        compare = frame_source(compare, "compare")
        if compare[np.array([0])].shape[1:] != first.shape:
            raise ParameterError(f"compare: expected frames of shape {first.shape}")
        cidx = np.minimum(idx, len(compare) - 1)
    with Renderer(faces, neutral, width=size, height=size, backend=backend, part=part) as r:
        def frames() -> Iterator[np.ndarray]:
            # frames are fetched (and, from a lazy source, computed) in blocks: batched
            # normals, bounded memory
            for start in range(0, len(idx), NORMALS_BLOCK):
                block = np.asarray(vertices[idx[start:start + NORMALS_BLOCK]], dtype=np.float64)
                normals = vertex_normals(block, faces)
                if compare is not None:
                    cblock = np.asarray(compare[cidx[start:start + NORMALS_BLOCK]], np.float64)
                for n in range(len(block)):
                    i = idx[start + n]
                    img = r.render(block[n], normals[n],
                                   None if points is None else points[min(i, len(points) - 1)])
                    if compare is not None:
                        j = cidx[start + n]
                        pts = None if compare_points is None else compare_points[
                            min(j, len(compare_points) - 1)]
                        img = np.hstack([img, r.render(cblock[n], points=pts)])
                    yield img

        write_mp4(path, frames(), fps=fps, audio=audio, audio_samples=audio_samples,
                  audio_rate=audio_rate)
    log.info("wrote %s: %d frames at %g fps (%s)", path, len(idx), fps, r.backend)
    return Path(path)


def frame_source(frames, name: str = "vertices"):
    """An array (T, V, 3), or a lazy source of frames: anything with ``len()`` whose
    ``source[index_array]`` returns those frames as (n, V, 3) (e.g. a deformation computed on
    demand, so that long speech never holds every frame in memory)."""
    if isinstance(frames, np.ndarray) or not (hasattr(frames, "__len__")
                                              and hasattr(frames, "__getitem__")):
        frames = np.asarray(frames, dtype=np.float64)
        if frames.ndim != 3 or frames.shape[2] != 3:
            raise ParameterError(f"{name}: expected shape (T, V, 3), got {frames.shape}")
    if len(frames) == 0:
        raise ParameterError(f"{name}: no frames")
    probe = np.asarray(frames[np.array([0])])
    if probe.ndim != 3 or probe.shape[0] != 1 or probe.shape[2] != 3:
        raise ParameterError(f"{name}: frames must come as (n, V, 3), got {probe.shape}")
    return frames


def _speech_duration(audio, audio_samples, audio_rate) -> float | None:
    if audio_samples is not None:
        if not audio_rate:
            raise ParameterError("audio_rate: required with audio_samples")
        return len(audio_samples) / float(audio_rate)
    if audio is not None:
        import soundfile

        try:
            return soundfile.info(str(audio)).duration
        except RuntimeError as exc:
            raise DataError(audio, f"unreadable speech file ({exc})") from None
    return None


_STREAM = re.compile(r"Stream #\d+:\d+.*?: (Video|Audio): (\w+)")
_DURATION = re.compile(r"Duration: (\d+):(\d+):(\d+\.\d+)")


def probe_media(path: str | Path) -> dict:
    """Streams and durations of a media file, from ``ffmpeg -i`` and a decode pass.

    Returns
    -------
    dict
        ``{"duration": s, "streams": [("video", "h264"), ("audio", "aac")],
        "video_frames": n, "video_duration": s, "audio_duration": s}``.
    """
    ffmpeg = _ffmpeg()
    info = subprocess.run([ffmpeg, "-hide_banner", "-i", str(path)], capture_output=True,
                          text=True).stderr
    m = _DURATION.search(info)
    if m is None:
        raise DataError(path, "not a media file ffmpeg can read")
    h, mi, sec = m.groups()
    streams = [(kind.lower(), codec) for kind, codec in _STREAM.findall(info)]
    out = {"duration": int(h) * 3600 + int(mi) * 60 + float(sec), "streams": streams}
    for kind, flag in (("video", "-an"), ("audio", "-vn")):
        if any(k == kind for k, _ in streams):
            dec = subprocess.run([ffmpeg, "-hide_banner", "-i", str(path), flag, "-f", "null",
                                  "-"], capture_output=True, text=True).stderr
            times = re.findall(r"time=(\d+):(\d+):(\d+\.\d+)", dec)
            hh, mm, ss = times[-1]
            out[f"{kind}_duration"] = int(hh) * 3600 + int(mm) * 60 + float(ss)
            if kind == "video":
                frames = re.findall(r"frame=\s*(\d+)", dec)
                out["video_frames"] = int(frames[-1])
    return out
