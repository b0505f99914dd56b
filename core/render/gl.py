"""The headless GL renderer: moderngl on an offscreen EGL context.

No display and no GPU are needed: on a machine without one, Mesa's llvmpipe renders on
the CPU; where a GPU's EGL driver is installed, EGL's first device (or ``device_index``)
is used. Images are drawn into an RGBA32F framebuffer and returned as float32
premultiplied RGBA, row 0 at the top. Why float: an RGBA8 target rounds every one of
hundreds of low-alpha blends and drifts by up to 0.2 (see the field notes); in float the
image matches the numpy reference (:mod:`haarvol.render.reference`) to ~1e-5.

Two methods, both from the seed thesis (section 3.4):

``"planes3d"``
    The volume is one 3-D texture; planes perpendicular to the view direction are cut
    with the volume box into convex polygons (on the CPU, all planes in one vertex
    buffer) and drawn back to front, sampled trilinearly.
``"stacks2d"``
    Three stacks of 2-D textures (texture arrays: one per axis, made when first needed)
    hold the slices along x, y and z; the stack most facing the viewer is drawn, one
    axis-aligned rectangle per slice, back to front, each sampled bilinearly.

Both blend with premultiplied "over" (``ONE, ONE_MINUS_SRC_ALPHA``) and correct each
fragment's opacity for the length of its ray between two planes, ``step / |cos|``, so
neither the plane count nor the viewing angle changes the brightness, and anisotropic
spacing is honoured because every position is in world units.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError, MissingDependencyError
from haarvol.render.camera import Camera, Frame
from haarvol.render.geometry import (
    METHODS,
    Prepared,
    Slices,
    clip_planes,
    default_planes,
    jitter_pattern,
    prepare,
    stack_slices,
    view_planes,
)
from haarvol.render.reference import resolve_transfer
from haarvol.render.transfer import TransferFunction

__all__ = ["Renderer", "GLVolume", "NoGLContextError", "EGL_PACKAGES", "require_moderngl"]

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
_INSTALL = (f"install the EGL packages (Debian/Ubuntu: apt-get install {EGL_PACKAGES}) "
            "and the extra: pip install 'haarvol[render]'")


class NoGLContextError(MissingDependencyError):
    """No OpenGL context could be made (no EGL library, no Mesa driver, no device)."""


def require_moderngl() -> Any:
    try:
        import moderngl
    except ImportError as exc:
        raise MissingDependencyError(
            f"haarvol.render needs moderngl (>= 5.10), which is not importable ({exc}): {_INSTALL}") from exc
    return moderngl


_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_world;
in vec3 in_tex;
out vec3 v_world;
out vec3 v_tex;
void main() {
    v_world = in_world;
    v_tex = in_tex;
    gl_Position = mvp * vec4(in_world, 1.0);
}
"""

# Classification, jitter and opacity correction, shared by both methods. The transfer
# table is interpolated by hand with texelFetch: exact float arithmetic on any GPU, where
# a hardware-filtered lookup may use 8-bit weights. The jitter offset is fetched from the
# same float32 table the numpy reference reads, so both shift every sample alike.
_SHADE = """
uniform sampler2D lut;
uniform sampler2D jitter_table;   // (64, 64) offsets in [0, 1), geometry.jitter_pattern
uniform int jitter;
uniform int lut_n;
uniform int rgba_mode;
uniform float c0;        // window coordinate t = c0 + c1 * texel
uniform float c1;
uniform float ratio;     // plane step / opacity unit
uniform float step;      // world distance between planes
uniform int perspective;
uniform vec3 eye;
uniform vec3 forward;
uniform vec3 axis;       // the planes' normal
uniform vec3 inv_extent; // 1 / the world size the texture spans (xyz)
in vec3 v_world;
in vec3 v_tex;
out vec4 colour;

vec3 ray_dir() { return perspective == 1 ? normalize(v_world - eye) : forward; }

// how far along the normal this pixel's sample moves: within its slab of depth
float offset() {
    if (jitter == 0) return 0.0;
    return (texelFetch(jitter_table, ivec2(gl_FragCoord.xy) % 64, 0).r - 0.5) * step;
}

vec4 classify(vec4 s) {
    if (rgba_mode == 1) return s;
    float t = clamp(c0 + c1 * s.r, 0.0, 1.0);
    float x = t * float(lut_n - 1);
    int i0 = min(int(floor(x)), lut_n - 2);
    return mix(texelFetch(lut, ivec2(i0, 0), 0), texelFetch(lut, ivec2(i0 + 1, 0), 0), x - float(i0));
}

vec4 shade(vec4 s, float cos_normal) {
    vec4 c = classify(s);
    float a = 1.0 - pow(1.0 - clamp(c.a, 0.0, 1.0), ratio / abs(cos_normal));
    return vec4(c.rgb * a, a);
}
"""

_FRAGMENT_3D = "#version 330\nuniform sampler3D volume;\n" + _SHADE + """
void main() {
    vec3 dir = ray_dir();
    float cos_normal = dot(dir, axis);
    vec3 shift = dir * (offset() / cos_normal);
    colour = shade(texture(volume, v_tex + shift * inv_extent), cos_normal);
}
"""

# A jittered sample of a stack lies between two layers: both are sampled bilinearly and
# mixed, which is trilinear filtering (clamped at the first and last layer, as GL clamps).
_FRAGMENT_2D = "#version 330\nuniform sampler2DArray stack;\n" + _SHADE + """
uniform ivec2 layer_axes;  // world axes of the layer's cols and rows
uniform float inv_pitch;   // 1 / the world distance between neighbouring layers
uniform float last_layer;
void main() {
    vec3 dir = ray_dir();
    float cos_normal = dot(dir, axis);
    float d = offset();
    vec3 shift = dir * (d / cos_normal);
    vec2 uv = v_tex.xy + vec2(shift[layer_axes.x] * inv_extent[layer_axes.x],
                              shift[layer_axes.y] * inv_extent[layer_axes.y]);
    float layer = v_tex.z + d * inv_pitch;
    float l0 = floor(layer);
    vec4 s0 = texture(stack, vec3(uv, clamp(l0, 0.0, last_layer)));
    vec4 s1 = texture(stack, vec3(uv, clamp(l0 + 1.0, 0.0, last_layer)));
    colour = shade(mix(s0, s1, layer - l0), cos_normal);
}
"""

# world axis -> (texel transpose from (z, y, x), world axes of the layer's cols and rows)
_STACK_LAYOUT = {0: ((2, 0, 1), 1, 2), 1: ((1, 0, 2), 0, 2), 2: ((0, 1, 2), 0, 1)}


@dataclass(eq=False)
class GLVolume:
    """A volume uploaded to one renderer: its 3-D texture and its 2-D stacks, made on
    first use and kept for later frames."""

    renderer: Renderer
    prepared: Prepared
    _texture3d: Any = None
    _stacks: dict[int, Any] = field(default_factory=dict)

    def texture3d(self) -> Any:
        if self._texture3d is None:
            p = self.prepared
            self.renderer._check_size(p.shape_xyz, "GL_MAX_3D_TEXTURE_SIZE", "3-D texture")
            tex = self.renderer.ctx.texture3d(p.shape_xyz, p.components, p.texels.tobytes(), alignment=1,
                                              dtype=p.gl_dtype)
            _linear_clamped(tex, self.renderer.moderngl)
            self._texture3d = tex
        return self._texture3d

    def stack(self, axis: int) -> Any:
        if axis not in self._stacks:
            p = self.prepared
            order, _, _ = _STACK_LAYOUT[axis]
            axes = order + (3,) if p.rgba else order
            layers = np.ascontiguousarray(p.texels.transpose(axes))   # (layer, rows, cols[, c])
            size = (layers.shape[2], layers.shape[1], layers.shape[0])
            self.renderer._check_size(size[:2], "GL_MAX_TEXTURE_SIZE", "2-D texture")
            self.renderer._check_size(size[2:], "GL_MAX_ARRAY_TEXTURE_LAYERS", "texture array")
            tex = self.renderer.ctx.texture_array(size, p.components, layers.tobytes(), alignment=1,
                                                  dtype=p.gl_dtype)
            _linear_clamped(tex, self.renderer.moderngl)
            self._stacks[axis] = tex
        return self._stacks[axis]

    def release(self) -> None:
        for tex in [self._texture3d, *self._stacks.values()]:
            if tex is not None:
                tex.release()
        self._texture3d, self._stacks = None, {}


def _linear_clamped(texture: Any, moderngl: Any) -> None:
    texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
    texture.repeat_x = texture.repeat_y = False           # clamp to edge, as the reference does
    if hasattr(texture, "repeat_z"):
        texture.repeat_z = False


class Renderer:
    """An offscreen renderer of ``size = (width, height)`` pixels.

    ``backend="egl"`` needs no display. Use as a context manager or call
    :meth:`release`. One renderer is one GL context: keep it and reuse uploaded
    volumes (:meth:`upload`) across frames; contexts are not shared between threads.
    """

    def __init__(self, size: tuple[int, int] = (256, 256), *, backend: str = "egl",
                 device_index: int | None = None) -> None:
        self.moderngl = moderngl = require_moderngl()
        settings: dict[str, Any] = {"standalone": True, "backend": backend, "require": 330}
        if device_index is not None:
            settings["device_index"] = int(device_index)
        try:
            self.ctx = moderngl.create_context(**settings)
        except Exception as exc:  # glcontext raises bare Exceptions naming the missing library
            raise NoGLContextError(f"no OpenGL context could be made through {backend.upper()} ({exc}); "
                                   f"haarvol.render draws offscreen on Mesa llvmpipe or a GPU: {_INSTALL}") from exc
        self.program3d = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT_3D)
        self.program2d = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT_2D)
        self._lut: Any = None
        self._lut_table: NDArray[np.float32] | None = None
        pattern = jitter_pattern()
        self._jitter = self.ctx.texture(pattern.shape[::-1], 1, pattern.tobytes(), dtype="f4")
        self._jitter.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._fbo: Any = None
        self.size = (0, 0)
        self.resize(size)
        self.last: dict[str, Any] = {}

    # -- set-up ------------------------------------------------------------------

    @property
    def info(self) -> dict[str, Any]:
        """``GL_RENDERER``, ``GL_VERSION`` and the limits the renderer checks."""
        return dict(self.ctx.info)

    @property
    def device(self) -> str:
        return str(self.ctx.info.get("GL_RENDERER", "unknown"))

    def resize(self, size: tuple[int, int]) -> None:
        size = (int(size[0]), int(size[1]))
        if size == self.size:
            return
        if min(size) < 1:
            raise InvalidInputError(f"image size must be at least 1x1, got {size[0]}x{size[1]}")
        self._check_size(size, "GL_MAX_RENDERBUFFER_SIZE", "image")
        if self._fbo is not None:
            for attachment in self._fbo.color_attachments:
                attachment.release()
            self._fbo.release()
        colour = self.ctx.renderbuffer(size, 4, dtype="f4")
        self._fbo = self.ctx.framebuffer(color_attachments=[colour])
        self.size = size

    def _check_size(self, sizes: Sequence[int], limit_name: str, what: str) -> None:
        limit = int(self.ctx.info.get(limit_name) or 0)
        if limit and max(sizes) > limit:
            raise InvalidInputError(f"the {what} would be {'x'.join(map(str, sizes))}, beyond this GL's "
                                    f"{limit_name} = {limit}; render a coarser level")

    def upload(self, volume: NDArray[Any] | Prepared, spacing: Sequence[float] = (1.0, 1.0, 1.0), *,
               extent: Sequence[float] | None = None) -> GLVolume:
        """Prepare and keep ``volume`` (``(z, y, x)`` or ``(z, y, x, 4)``, any dtype);
        ``spacing`` is ``(dz, dy, dx)``, ``extent`` the world size to draw (``(z, y, x)``)."""
        prepared = volume if isinstance(volume, Prepared) else prepare(volume, spacing, extent=extent)
        return GLVolume(self, prepared)

    def _lut_texture(self, table: NDArray[np.float32]) -> Any:
        if self._lut_table is None or not np.array_equal(table, self._lut_table):
            if self._lut is not None:
                self._lut.release()
            self._lut = self.ctx.texture((len(table), 1), 4, np.ascontiguousarray(table, np.float32).tobytes(),
                                         dtype="f4")
            self._lut.filter = (self.moderngl.NEAREST, self.moderngl.NEAREST)
            self._lut_table = table.copy()
        return self._lut

    # -- drawing -----------------------------------------------------------------

    def draw(self, volume: GLVolume, *, transfer: TransferFunction | str | None = None,
             camera: Camera | None = None, method: str = "planes3d", planes: int | None = None,
             jitter: bool = True) -> Frame:
        """Draw one frame into the framebuffer (no read-back); returns the resolved camera."""
        if method not in METHODS:
            raise InvalidInputError(f"method must be one of {METHODS}, got {method!r}")
        if volume.renderer is not self:
            raise InvalidInputError("this volume was uploaded to another renderer")
        prepared = volume.prepared
        tf = resolve_transfer(transfer, prepared)
        frame = (camera or Camera()).frame(prepared.box, self.size)
        if method == "planes3d":
            count = planes if planes is not None else default_planes(frame, prepared.box, prepared.min_spacing)
            depths, step = view_planes(frame, prepared.box, count)
            triangles = clip_planes(frame, prepared.box, depths).reshape(-1, 3)
            tex = triangles / prepared.tex_extent
            program, texture, axis = self.program3d, volume.texture3d(), frame.forward
            self.last = {"method": method, "planes": len(depths), "step": step, "triangles": len(triangles) // 3}
            layout: dict[str, Any] = {}
        else:
            slices = stack_slices(frame, prepared, planes)
            triangles, tex = _slice_rectangles(prepared, slices)
            step = slices.step
            program, texture, axis = self.program2d, volume.stack(slices.axis), np.eye(3)[slices.axis]
            self.last = {"method": method, "planes": len(slices.indices), "step": step, "axis": "xyz"[slices.axis],
                         "triangles": len(triangles) // 3}
            _, col_axis, row_axis = _STACK_LAYOUT[slices.axis]
            layers = prepared.shape_xyz[slices.axis]
            layout = {"layer_axes": (col_axis, row_axis), "last_layer": float(layers - 1),
                      "inv_pitch": layers / float(prepared.tex_extent[slices.axis])}
        self.last["transfer"] = tf  # resolved: what the frame was drawn with
        self.last["jitter"] = jitter
        self._set_uniforms(program, frame, prepared, tf, step, axis, {**layout, "jitter": int(jitter)})
        fbo = self._fbo
        fbo.use()
        self.ctx.viewport = (0, 0, *self.size)
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        if len(triangles) == 0:
            return frame
        vertices = np.concatenate([triangles, tex], axis=1).astype(np.float32)
        buffer = self.ctx.buffer(vertices.tobytes())
        vao = self.ctx.vertex_array(program, [(buffer, "3f 3f", "in_world", "in_tex")])
        texture.use(location=0)
        self._lut_texture(tf.table).use(location=1)
        self._jitter.use(location=2)
        self.ctx.disable(self.moderngl.DEPTH_TEST | self.moderngl.CULL_FACE)
        self.ctx.enable(self.moderngl.BLEND)
        self.ctx.blend_func = self.moderngl.ONE, self.moderngl.ONE_MINUS_SRC_ALPHA
        self.ctx.blend_equation = self.moderngl.FUNC_ADD
        try:
            vao.render(self.moderngl.TRIANGLES)   # one draw call: GL blends primitives in order
        finally:
            vao.release()
            buffer.release()
        return frame

    def _set_uniforms(self, program: Any, frame: Frame, prepared: Prepared, tf: TransferFunction, step: float,
                      axis: NDArray[np.float64], extra: dict[str, Any]) -> None:
        unit = tf.unit
        assert unit is not None  # resolve_transfer always sets it
        values: dict[str, Any] = {**extra,
            "mvp": tuple(frame.view_projection.astype(np.float32).T.ravel()),   # column-major for GL
            "lut_n": len(tf.table),
            "rgba_mode": int(prepared.rgba),
            "ratio": step / unit,
            "step": step,
            "inv_extent": tuple(float(1.0 / e) for e in prepared.tex_extent),
            "perspective": int(not frame.orthographic),
            "eye": tuple(frame.eye),
            "forward": tuple(frame.forward),
            "axis": tuple(float(a) for a in axis),
        }
        if not prepared.rgba:
            low, high = tf.window_ends()
            span = high - low
            values["c0"] = (prepared.offset - low) / span
            values["c1"] = prepared.scale / span
        sampler = "volume" if program is self.program3d else "stack"
        values[sampler] = 0
        values["lut"] = 1
        values["jitter_table"] = 2
        for name, value in values.items():
            member = program.get(name, None)   # the GLSL compiler drops uniforms a shader ignores
            if member is not None:
                member.value = value

    def read(self) -> NDArray[np.float32]:
        """The framebuffer as ``(height, width, 4)`` float32 premultiplied RGBA, top row first."""
        width, height = self.size
        raw = self._fbo.read(components=4, dtype="f4")
        return np.frombuffer(raw, np.float32).reshape(height, width, 4)[::-1].copy()

    def finish(self) -> None:
        self.ctx.finish()

    def render(self, volume: NDArray[Any] | Prepared | GLVolume, spacing: Sequence[float] = (1.0, 1.0, 1.0), *,
               transfer: TransferFunction | str | None = None, camera: Camera | None = None,
               method: str = "planes3d", planes: int | None = None, extent: Sequence[float] | None = None,
               jitter: bool = True) -> NDArray[np.float32]:
        """Render and read back one image (see the module docstring).

        ``volume``: an uploaded :class:`GLVolume`, or an array (``(z, y, x)`` scalar of
        any dtype, or ``(z, y, x, 4)`` RGBA) with ``spacing`` ``(dz, dy, dx)`` and
        optional ``extent``, uploaded for this frame only. ``transfer``: a
        :class:`TransferFunction` or preset name (default ``"auto"``, from the values:
        :func:`~haarvol.render.reference.resolve_transfer`). ``planes``: view-aligned planes (default one per smallest
        voxel spacing of depth) or slices of the stack (default all of them). ``jitter``
        (default on): every pixel's samples move along its ray within their slab by a fixed
        per-pixel offset (:func:`~haarvol.render.geometry.jitter_pattern`), so the bands that
        planes at fixed depths cut into a surface break up into fine, reproducible grain;
        ``False`` samples at the planes themselves, as the thesis does.
        """
        handle = volume if isinstance(volume, GLVolume) else self.upload(volume, spacing, extent=extent)
        try:
            self.draw(handle, transfer=transfer, camera=camera, method=method, planes=planes, jitter=jitter)
            return self.read()
        finally:
            if handle is not volume:  # uploaded for this frame only
                handle.release()

    def release(self) -> None:
        if getattr(self, "ctx", None) is None:
            return
        self.ctx.release()
        self.ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _slice_rectangles(prepared: Prepared, slices: Slices) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two triangles per slice (world xyz) and their (u, v, layer) texture coordinates."""
    axis = slices.axis
    _, col_axis, row_axis = _STACK_LAYOUT[axis]
    box = prepared.box
    corners = np.array([(0, 0), (1, 0), (1, 1), (0, 0), (1, 1), (0, 1)], np.float64)   # (col, row) fractions
    n = len(slices.positions)
    world = np.zeros((n, 6, 3))
    world[:, :, axis] = slices.positions[:, None]
    world[:, :, col_axis] = corners[:, 0] * box[col_axis]
    world[:, :, row_axis] = corners[:, 1] * box[row_axis]
    tex = np.empty((n, 6, 3))
    tex[..., 0] = world[..., col_axis] / prepared.tex_extent[col_axis]
    tex[..., 1] = world[..., row_axis] / prepared.tex_extent[row_axis]
    tex[..., 2] = slices.indices[:, None].astype(np.float64)
    return world.reshape(-1, 3), tex.reshape(-1, 3)
