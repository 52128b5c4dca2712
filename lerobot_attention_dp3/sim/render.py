"""Fast offscreen RGB-D and segmentation rendering of one fixed MuJoCo camera.

Colour and depth come from a single render pass (``mjr_readPixels`` reads both buffers), segmentation
from a second, unlit pass; multisampling, shadows, reflections and the skybox are off. With
``MUJOCO_GL=egl`` this runs headless (on a CPU-only machine Mesa's llvmpipe does the work).
"""

from __future__ import annotations

import mujoco
import numpy as np

_OFF_FLAGS = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
)
_SEG_FLAGS = (mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR)


class RGBDRenderer:
    """Renders colour, metric z-depth and per-pixel geom ids of a fixed camera.

    One OpenGL context per renderer; the MuJoCo rendering context (meshes and textures uploaded to the
    GPU) is built on the first call and rebuilt if a different model is passed.

    Args:
        width, height: image size in pixels. ``model.vis.global_.offwidth/offheight`` of every model
            rendered must be at least this large, and ``model.vis.quality.offsamples`` should be 0.
    """

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._model: mujoco.MjModel | None = None
        self._context: mujoco.MjrContext | None = None
        self._scene: mujoco.MjvScene | None = None
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        self._seg = np.empty((height, width, 3), np.uint8)

    def _bind(self, model: mujoco.MjModel) -> None:
        if model is self._model:
            return
        if model.vis.global_.offwidth < self.width or model.vis.global_.offheight < self.height:
            raise ValueError(
                f"model offscreen buffer {model.vis.global_.offwidth}x{model.vis.global_.offheight} is "
                f"smaller than the {self.width}x{self.height} image: raise model.vis.global_.offwidth and "
                "offheight."
            )
        self._gl.make_current()
        if self._context is not None:
            self._context.free()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        for flag in _OFF_FLAGS:
            self._scene.flags[flag] = 0
        self._model = model

    def render(
        self, model: mujoco.MjModel, data: mujoco.MjData, camera_id: int, segmentation: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Render the current state of ``data`` from camera ``camera_id``.

        Returns:
            rgb: (H, W, 3) uint8, row 0 at the top of the image.
            depth_m: (H, W) float32 z-depth along the optical axis in metres; 0 where no surface was hit
                (the far clip plane).
            geom_ids: (H, W) int32 id of the model geom seen at each pixel, -1 for none; ``None`` unless
                ``segmentation``.
        """
        self._bind(model)
        self._gl.make_current()
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            model, data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._context)
        rgb = np.flipud(self._rgb).copy()
        depth_m = self._linear_depth(model, np.flipud(self._depth))
        if not segmentation:
            return rgb, depth_m, None
        for flag in _SEG_FLAGS:
            self._scene.flags[flag] = 1
        try:
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._seg, None, self._rect, self._context)
        finally:
            for flag in _SEG_FLAGS:
                self._scene.flags[flag] = 0
        seg = np.flipud(self._seg).astype(np.int32)
        segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)  # scene geom index + 1, 0 = nothing
        lookup = np.full(self._scene.ngeom + 1, -1, np.int32)
        for i in range(self._scene.ngeom):
            geom = self._scene.geoms[i]
            if geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and geom.segid >= 0:
                lookup[geom.segid + 1] = geom.objid
        return rgb, depth_m, lookup[np.clip(segid, 0, self._scene.ngeom)]

    @staticmethod
    def _linear_depth(model: mujoco.MjModel, buffer: np.ndarray) -> np.ndarray:
        """Metric z-depth from MuJoCo's reversed-Z depth buffer (1 at the near plane, 0 at the far plane)."""
        near = np.float64(model.vis.map.znear * model.stat.extent)
        far = np.float64(model.vis.map.zfar * model.stat.extent)
        d = buffer.astype(np.float64)
        z = (far * near / (far - near)) / (d + near / (far - near))
        z[d <= 0.0] = 0.0
        return z.astype(np.float32)

    def close(self) -> None:
        """Free the OpenGL resources; the renderer cannot be used afterwards."""
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None
        self._model = None
