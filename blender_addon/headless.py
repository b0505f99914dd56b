"""What headless scripts (``blender -b --python``, or ``python`` with the bpy module)
need around the operators: a camera framing a volume, a small Cycles set-up that shows
the data as it is, a render into a file, and the loop that streams synchronously.

``samples/stream_to_blend.py``, the tests and the benchmark use these; nothing here is
needed inside the UI.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from haarvol.scene.cameras import orbit_camera
from haarvol.scene.frames import volume_box_xyz

from . import props, session
from .targets.objects import frame_to_world
from .views import camera_forward, face


def world_box(root: Any) -> tuple[np.ndarray, np.ndarray]:
    """The world bounding box of the root's whole volume."""
    low, high = volume_box_xyz(props.get(root, "shape"), props.get(root, "spacing"))
    m = np.array(frame_to_world(root))
    corners = np.array([[x, y, z, 1.0] for x in (low[0], high[0]) for y in (low[1], high[1])
                        for z in (low[2], high[2])]) @ m.T
    return corners[:, :3].min(axis=0), corners[:, :3].max(axis=0)


def frame_camera(scene: Any, roots: Any, *, azimuth: float = 60.0, elevation: float = 15.0,
                 lens: float = 50.0) -> Any:
    """The scene camera (made if missing) orbiting the volume of a root (or of several);
    returns it."""
    roots = roots if isinstance(roots, (list, tuple)) else [roots]
    camera = scene.camera
    if camera is None or camera.type != "CAMERA":
        data = bpy.data.cameras.new("HaarVol camera")
        camera = bpy.data.objects.new("HaarVol camera", data)
        scene.collection.objects.link(camera)
        scene.camera = camera
    camera.data.lens = lens
    camera.data.sensor_fit = "AUTO"
    boxes = [world_box(root) for root in roots]
    low = np.min([b[0] for b in boxes], axis=0)
    high = np.max([b[1] for b in boxes], axis=0)
    fov = camera.data.angle
    camera.matrix_world = Matrix(orbit_camera(low, high, azimuth=azimuth, elevation=elevation, fov=fov).tolist())
    radius = float(np.linalg.norm(high - low))
    camera.data.clip_start = radius * 1e-3
    camera.data.clip_end = radius * 10.0
    return camera


# Cycles samples per pixel by target, for renders at 512 pixels of level 0 of the bundled
# sample within about 30 s on two CPU cores (measured on an idle one: volume 23.5 s at 8,
# 35 s at 12; planes 19 s at 4, 61 s at 12). Plane stacks are emission and transparency only,
# each path through them exact, so samples only anti-alias: 4 against 12 is 53 dB PSNR;
# the classic ray march of a volume object, 8 against 12, 61 dB
SAMPLES = {"VOLUME": 8, "PLANES": 4}


def default_samples(scene: Any) -> int:
    """The samples the scene's roots need: the most that any root's target asks for
    (:data:`SAMPLES`); a scene without roots gets the volume target's."""
    wanted = [SAMPLES.get(str(props.get(root, "target", "VOLUME")), SAMPLES["VOLUME"]) for root in props.roots(scene)]
    return max(wanted, default=SAMPLES["VOLUME"])


def setup_render(scene: Any, *, size: int = 512, samples: int | None = None,
                 background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    """Cycles on the CPU, no denoising, a plain background, the Standard view (values
    shown as they are, so the transfer function's colours are what one sees), the
    classic ray-marched volumes (the unbiased default is far slower for the same picture).
    The defaults, 512 pixels and :func:`default_samples`, render level 0 of the bundled
    sample in 19-24 s on two CPU cores; no lights, as the materials are emissive."""
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = default_samples(scene) if samples is None else samples
    cycles.use_denoising = False
    cycles.seed = 0
    if hasattr(cycles, "use_adaptive_sampling"):
        cycles.use_adaptive_sampling = False
    if hasattr(cycles, "volume_biased"):
        cycles.volume_biased = True
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    world = scene.world or bpy.data.worlds.new("HaarVol world")
    scene.world = world
    if world.node_tree is None:
        world.use_nodes = True
    background_node = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None)
    if background_node is not None:
        background_node.inputs["Color"].default_value = (*background, 1.0)
        background_node.inputs["Strength"].default_value = 1.0


def render(scene: Any, path: str, only: Any = None) -> np.ndarray:
    """Render the scene camera's view into ``path`` (PNG); returns the image as
    float RGB ``(height, width, 3)`` in [0, 1], row 0 at the top. Each root's target
    faces the camera first (plane stacks show the stack facing it); ``only``: a root to
    render alone (the others' objects are hidden from the render meanwhile)."""
    forward = camera_forward(scene)
    hidden = []
    for root in props.roots(scene):
        if only is not None and root != only:
            for obj in [root, *root.children]:   # a hidden root keeps its plane stacks hidden too
                if not obj.hide_render:
                    obj.hide_render = True
                    hidden.append(obj)
        elif forward is not None:
            face(root, forward)
    scene.render.filepath = path
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:
        for obj in hidden:
            obj.hide_render = False
    image = bpy.data.images.load(path, check_existing=False)
    try:
        w, h = image.size
        pixels = np.empty(w * h * image.channels, np.float32)
        image.pixels.foreach_get(pixels)
        return pixels.reshape(h, w, image.channels)[::-1, :, :3].astype(np.float64)
    finally:
        bpy.data.images.remove(image)


def stream(root: Any, goal: session.Goal, *, budget: int | None = None, roi_object: str | None = None,
           on_level: Callable[[int], None] | None = None) -> session.Session:
    """Stream ``root`` to ``goal`` here and now; ``on_level(level)`` after each level
    reaches the scene (e.g. to render it)."""
    if budget is None:
        budget = props.memory_budget(bpy.context)
    run = session.start(root, goal, budget=budget, roi_object=roi_object, use_timer=False)
    shown = int(props.get(root, "level", -1))
    while True:
        more = run.tick(0.0, threads=False)          # one unit per tick: a level is seen as it lands
        if run.level_shown != shown:
            shown = run.level_shown
            if on_level is not None:
                on_level(shown)
        if not more:
            return run
