"""Fast offscreen RGB-D and segmentation rendering of one fixed MuJoCo camera.

Colour and depth come from a single render pass (``mjr_readPixels`` reads both buffers), a geom's mask
from a second, unlit segmentation pass; multisampling, shadows, reflections and the skybox are off. With
``MUJOCO_GL=egl`` this runs headless (on a CPU-only machine Mesa's llvmpipe does the work).

The mask pass draws only the geoms of the masked geom's group (in the SO-101 scene: the table, the cube
and the distractors, a few dozen triangles, not the arm's 320,000 mesh faces, which make most of a
pass's cost on llvmpipe), then keeps the pixels where that geom is also the nearest surface of the
full pass: its depth there equals the full scene's, and anything in front of it (the arm) is nearer.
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
        self._group_depth = np.empty((height, width), np.float32)
        self._group_option = mujoco.MjvOption()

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
        self, model: mujoco.MjModel, data: mujoco.MjData, camera_id: int, mask_geom: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Render the current state of ``data`` from camera ``camera_id``.

        Returns:
            rgb: (H, W, 3) uint8, row 0 at the top of the image.
            depth_m: (H, W) float32 z-depth along the optical axis in metres; 0 where no surface was hit
                (the far clip plane).
            mask: (H, W) bool, the pixels where geom ``mask_geom`` is the nearest surface; ``None``
                unless ``mask_geom`` is given.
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
        if mask_geom is None:
            return rgb, depth_m, None
        return rgb, depth_m, self._visible_mask(model, data, mask_geom)

    def _visible_mask(self, model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> np.ndarray:
        """(H, W) bool: where ``geom`` is drawn in a segmentation pass of its own group only and the full
        pass just read (``self._depth``, MuJoCo's reversed-Z buffer: larger is nearer) saw nothing nearer.
        A geom of a group that the colour pass hides (3-5 by MuJoCo's default) is never visible."""
        group = model.geom_group[geom]
        if not self._option.geomgroup[group]:
            return np.zeros((self.height, self.width), bool)
        self._group_option.geomgroup[:] = 0
        self._group_option.geomgroup[group] = 1
        mujoco.mjv_updateScene(
            model, data, self._group_option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        for flag in _SEG_FLAGS:
            self._scene.flags[flag] = 1
        try:
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._seg, self._group_depth, self._rect, self._context)
        finally:
            for flag in _SEG_FLAGS:
                self._scene.flags[flag] = 0
        seg = self._seg.astype(np.int32)
        segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)  # scene geom index + 1, 0 = nothing
        target = np.zeros(self._scene.ngeom + 1, bool)
        for i in range(self._scene.ngeom):
            drawn = self._scene.geoms[i]
            if drawn.objtype == mujoco.mjtObj.mjOBJ_GEOM and drawn.objid == geom and drawn.segid >= 0:
                target[drawn.segid + 1] = True
        # The same triangles rasterise to bitwise the same depth in both passes, so where the geom is the
        # nearest surface of the full pass the two buffers are equal; anything drawn in front of it there
        # (the arm, absent from this pass) is nearer.
        unoccluded = self._group_depth >= self._depth
        return np.flipud(target[np.clip(segid, 0, self._scene.ngeom)] & unoccluded).copy()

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
