"""The mast camera's view, rendered from a Run's truth with MuJoCo on EGL (optional:
``--camera-images``), and logged to a recording as JPEG images with their pinhole."""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass

import numpy as np
import rerun as rr

from ..errors import InputError
from .scene import IMAGE_ENTITY, TIMELINE, camera_settings, heightmap_of

MAX_IMAGE_FOV_DEG = 170.0  # a pinhole image of a wider view is all edge
MAX_IMAGE_SIDE = 4096  # pixels
MIN_IMAGE_SIDE = 64

def image_size(height: int, aspect: float) -> tuple[int, int]:
    """``(width, height)`` in pixels of an image ``height`` high with width / height
    ``aspect``, scaled so that neither side exceeds ``MAX_IMAGE_SIDE`` nor falls below
    ``MIN_IMAGE_SIDE`` (a very wide or very tall view keeps its shape)."""
    width = height * aspect
    scale = min(1.0, MAX_IMAGE_SIDE / max(width, height))
    scale = max(scale, MIN_IMAGE_SIDE / min(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


class MastCameraRenderer:
    """Renders the model's ``mast_camera`` from a Run's truth with ``mujoco.Renderer`` on
    EGL (headless), with the field of view of the Run's stereo camera: the vertical one
    as the camera's ``fovy``, the horizontal one by the image's width. The model is rebuilt
    from the Run's terrain (rocks, if the scenario had them, are not in the Run and are not
    drawn)."""

    def __init__(self, run, height: int = 320):
        import mujoco

        from ..sim.model import ModelIds, build_model

        self._mujoco = mujoco
        self.model = build_model(heightmap_of(run))
        self.data = mujoco.MjData(self.model)
        ids = ModelIds.of(self.model)
        root = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "root")
        self._root = int(self.model.jnt_qposadr[root])
        self._wheels, self._mast = ids.wheel_qpos, ids.mast_qpos
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "mast_camera")
        if cam < 0:
            raise InputError("models/rover.xml: no camera named 'mast_camera'; the mast camera images need it")
        (fov_h, fov_v), _ = camera_settings(run)
        if not (fov_h < math.radians(MAX_IMAGE_FOV_DEG) and fov_v < math.radians(MAX_IMAGE_FOV_DEG)):
            raise InputError(f"camera images: a field of view of {math.degrees(fov_h):g} x {math.degrees(fov_v):g} deg "
                             f"cannot be rendered as one pinhole image; it needs both below {MAX_IMAGE_FOV_DEG:g} deg "
                             "(or leave camera images off)")
        self.model.cam_fovy[cam] = math.degrees(fov_v)
        self.fovy = fov_v
        self.width, self.height = image_size(int(height), math.tan(fov_h / 2) / math.tan(fov_v / 2))
        glob = self.model.vis.global_  # the offscreen buffer must hold the image
        glob.offwidth, glob.offheight = max(glob.offwidth, self.width), max(glob.offheight, self.height)
        self.renderer = _egl_renderer(self.model, self.height, self.width)
        self.run = run

    def render(self, t: float) -> np.ndarray:
        """RGB image (H, W, 3) uint8 of the true state at time ``t`` (s)."""
        run, d, m = self.run, self.data, self.model
        k = int(np.clip(np.searchsorted(run.truth_t, t - 1e-9), 0, len(run.truth_t) - 1))
        d.qpos[self._root:self._root + 3] = run.truth_pos[k]
        d.qpos[self._root + 3:self._root + 7] = run.truth_quat[k]
        d.qpos[self._wheels] = run.truth_wheel_angles[k]
        d.qpos[self._mast] = run.truth_mast[k]
        self._mujoco.mj_forward(m, d)
        self.renderer.update_scene(d, camera="mast_camera")
        self._add_landmarks(run.truth_pos[k])
        return self.renderer.render().copy()

    def _add_landmarks(self, centre, radius: float = 0.15, within: float = 40.0) -> None:
        """Draw the true landmarks near the rover as yellow spheres (the Run holds their
        positions, not the rock meshes)."""
        mj, scene = self._mujoco, self.renderer.scene
        near = self.run.landmarks[np.linalg.norm(self.run.landmarks[:, :2] - centre[:2], axis=1) <= within]
        size, eye, rgba = np.array([radius, 0, 0]), np.eye(3).ravel(), np.array([1.0, 0.82, 0.0, 1.0], np.float32)
        for p in near:
            if scene.ngeom >= scene.maxgeom:
                break
            mj.mjv_initGeom(scene.geoms[scene.ngeom], mj.mjtGeom.mjGEOM_SPHERE, size, p, eye, rgba)
            scene.ngeom += 1

    def close(self) -> None:
        """Free the GL context (again: nothing)."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def check_egl() -> None:
    """InputError (one line, as :class:`MastCameraRenderer` says it) unless a headless EGL
    renderer can be made here: for a caller that wants to know before its work."""
    import mujoco

    _egl_renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()


def _egl_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` on an EGL context. MuJoCo picks its GL backend from
    ``MUJOCO_GL`` when it is first imported; if that was not ``egl``, the EGL context class
    is put in place for the construction of this one renderer."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    hint = "mast camera images need headless OpenGL (EGL): install libegl1 / a GPU driver, run with MUJOCO_GL=egl, or leave camera images off"
    try:
        import mujoco

        try:
            from mujoco.rendering.classic import gl_context  # where mujoco.Renderer takes it from (4.x, late 3.x)
        except ImportError:
            from mujoco import gl_context  # earlier 3.x (3.3)

        egl_cls = getattr(gl_context, "GLContext", None)
        if egl_cls is None or egl_cls.__module__.split(".")[1:2] != ["egl"]:
            from mujoco.egl import GLContext as egl_cls  # noqa: N813
        saved = getattr(gl_context, "GLContext", None)
        gl_context.GLContext = egl_cls
        try:
            renderer = mujoco.Renderer(model, height, width)
        finally:
            gl_context.GLContext = saved
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001  (ImportError, RuntimeError, mujoco.FatalError, EGL errors)
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        # mujoco.egl's refusal of another PYOPENGL_PLATFORM leaves its format unfilled ("set to {!r}")
        msg = msg.replace("{!r}", repr(os.environ.get("PYOPENGL_PLATFORM")))
        raise InputError(f"{hint} ({type(exc).__name__}: {msg})") from None
    return renderer


@dataclass
class CameraImages:
    """The mast camera's view at every camera frame of a Run, as JPEG, with its pinhole:
    vertical field of view ``fovy`` (rad) and the image's ``width`` x ``height`` (pixels)."""

    fovy: float
    width: int
    height: int
    jpegs: list


def render_camera_images(run, image_height: int = 320, quality: int = 85, renderer=None,
                         progress: bool = False) -> CameraImages:
    """Render the mast camera at every camera frame (with ``renderer``, a
    :class:`MastCameraRenderer`, or a new one ``image_height`` pixels high, as wide as the
    camera's field of view makes it; closed after). ``progress``: a bar over the frames on
    a terminal (rendering takes most of a second a frame without a GPU)."""
    from PIL import Image

    from ..progress import progress_bar

    r = renderer if renderer is not None else MastCameraRenderer(run, image_height)
    bar = progress_bar(progress, len(run.cam_t), "camera images", "frame")
    try:
        jpegs = []
        for t in run.cam_t:
            buf = io.BytesIO()
            Image.fromarray(r.render(float(t))).save(buf, format="JPEG", quality=quality)
            jpegs.append(buf.getvalue())
            if bar is not None:
                bar.update(1)
        return CameraImages(r.fovy, r.width, r.height, jpegs)
    finally:
        if bar is not None:
            bar.close()
        r.close()


def log_camera_images(rec, run, image_height: int = 320, quality: int = 85, renderer=None,
                      images: CameraImages | None = None) -> int:
    """Log the mast camera's images (``images``, or rendered now as
    :func:`render_camera_images` does) with their pinhole; returns the count."""
    if images is None:
        images = render_camera_images(run, image_height, quality, renderer)
    W, H = images.width, images.height
    # in pixels: given fov_y and aspect_ratio, rr.Pinhole sets its resolution to [aspect, 1]
    rec.log(IMAGE_ENTITY, rr.Pinhole(width=W, height=H, focal_length=0.5 * H / math.tan(0.5 * images.fovy),
                                     camera_xyz=rr.ViewCoordinates.FLU, image_plane_distance=1.0), static=True)
    for t, jpeg in zip(run.cam_t, images.jpegs):
        rec.set_time(TIMELINE, duration=float(t))
        rec.log(IMAGE_ENTITY, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
    return len(images.jpegs)


