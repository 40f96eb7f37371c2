"""Offscreen rendering of one triangle topology: moderngl on EGL, matplotlib fallback."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from talkface.errors import ParameterError, TalkfaceError
from talkface.io import GENERATOR, atomic_output
from talkface.synthesis.mesh import vertex_normals
from talkface.synthesis.render.camera import camera_matrices
from talkface.synthesis.render.colours import (
    BACKGROUND,
    EDGE_FADE_MM,
    INSIDE,
    IRIS,
    IRIS_ANGLE,
    MARKER_COLOUR,
    PART_COLOURS,
    PUPIL_ANGLE,
    SKIN,
    _eye_directions,
    _mouth_shadow,
    edge_fade,
    vertex_colours,
)
from talkface.synthesis.render.shaders import _FRAGMENT_SHADER, _VERTEX_SHADER

log = logging.getLogger(__name__)

DEFAULT_SIZE = 512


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
        # moderngl objects: its stubs type uniforms as a union of four kinds, so Any here
        self._ctx: Any = None
        self._prog: Any = None
        self._pvao: Any = None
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

        # the stubs declare **settings as dict values; backend is a str (moderngl docs)
        ctx: Any = moderngl.create_standalone_context(backend="egl")  # type: ignore[arg-type]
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

    def __exit__(self, *exc: object) -> None:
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


def _render_matplotlib(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray,
                       view: np.ndarray, proj: np.ndarray, width: int, height: int,
                       points: np.ndarray | None = None, colours: np.ndarray | None = None,
                       fade: np.ndarray | None = None) -> np.ndarray:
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


def _listed(rgb: np.ndarray) -> Any:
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
        imsave(tmp, image, format="png", metadata={"Software": GENERATOR})
    return path
