"""Depth-camera point clouds (and optional 84x84 RGB) from fixed MuJoCo cameras.

Why: every simulated env of the project observes a world-frame point cloud the way DP3 does:
render metric depth from one or more fixed cameras, back-project each pixel, crop to the
workspace box, farthest-point sample to a fixed count. One class does this for all envs.

Rendering uses EGL with shadows and offscreen multisampling off (measured on the software-EGL
development machine: shadows cost ~32 ms a frame, ~1 ms without), so the caller must set
``MUJOCO_GL=egl`` before importing mujoco; the package (envs/__init__.py) sets it when it is unset.
Back-projection, with f = (H/2) / tan(fovy/2):

    p_cam = (( u + 0.5 - W/2) d / f,  -(v + 0.5 - H/2) d / f,  -d)     (camera looks along -z)
    p_world = cam_xmat @ p_cam + cam_xpos

Sampling is deterministic (same points in, same points out): farthest-point sampling with the
`fpsample` package (its kd-line bucket variant, ~1 ms for 512 of a few thousand points) with a
fixed start index, so no random number is drawn. With fewer cropped points than
asked for, points are repeated (cyclically); with none at all, every point is the workspace
centre, so the cloud still lies inside the box.
"""
from __future__ import annotations



from collections.abc import Sequence  # noqa: E402

import fpsample  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

RGB_SIZE = 84  # the contract's image observation is 84 x 84 x 3


def prepare_model_for_offscreen(model: mujoco.MjModel, height: int, width: int) -> None:
    """Turn shadows and multisampling off and make the offscreen buffer big enough.

    Must run before a ``mujoco.Renderer`` is made for ``model`` (the GL context reads these once).
    """
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))


def farthest_point_indices(points: np.ndarray, num_points: int) -> np.ndarray:
    """Indices of ``num_points`` points of ``points`` (M, 3): deterministic FPS; all of them, cycled, if M <= num_points."""
    m = len(points)
    if m == 0:
        raise ValueError("farthest_point_indices needs at least one point; got an empty array")
    if m <= num_points:
        return np.resize(np.arange(m), num_points)
    pts = np.ascontiguousarray(points, dtype=np.float32)
    # kd-line bucket FPS ('QuickFPS'); h=3 is the fastest here for a few thousand points.
    height = 3 if m < 20000 else 7
    idx = fpsample.bucket_fps_kdline_sampling(pts, num_points, h=height, start_idx=0)
    return np.asarray(idx, dtype=np.int64)


class PointCloudCamera:
    """Renders depth (and optionally RGB) from fixed cameras of ``model`` and makes point clouds.

    Args:
        model: the compiled model; its visual quality settings are changed (shadows off).
        cameras: names or ids of fixed cameras (``<camera>`` elements); not the free camera.
        height, width: depth image size in pixels.
        num_points: points returned by :meth:`points`.
        workspace: ``(lo, hi)`` corners of the world-frame crop box, each 3 floats.
        rgb: also make an RGB renderer for :meth:`rgb` (84 x 84, first camera).

    Call :meth:`close` when done (or use it as a context manager): EGL contexts that are left to
    the garbage collector print errors at interpreter teardown.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: Sequence[str | int],
        height: int = 84,
        width: int = 84,
        num_points: int = 512,
        workspace: tuple[Sequence[float], Sequence[float]] = ((-1.0, -1.0, -0.05), (1.0, 1.0, 1.5)),
        rgb: bool = False,
    ) -> None:
        if len(cameras) == 0:
            raise ValueError("PointCloudCamera needs at least one camera name or id; got none")
        if num_points < 1 or height < 1 or width < 1:
            raise ValueError(
                f"num_points, height and width must be >= 1; got {num_points}, {height}, {width}"
            )
        self.model = model
        self.height, self.width, self.num_points = int(height), int(width), int(num_points)
        self.cam_ids = [self._camera_id(model, c) for c in cameras]
        lo, hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in workspace)
        if not np.all(lo < hi):
            raise ValueError(f"workspace lo must be < hi on every axis; got lo={lo}, hi={hi}")
        self.lo, self.hi = lo, hi
        self._center = ((lo + hi) / 2).astype(np.float32)
        self._renderers: list[mujoco.Renderer] = []
        prepare_model_for_offscreen(model, max(height, RGB_SIZE), max(width, RGB_SIZE))
        self._depth = mujoco.Renderer(model, self.height, self.width)
        self._renderers.append(self._depth)
        self._depth.enable_depth_rendering()
        self._rgb: mujoco.Renderer | None = None
        if rgb:
            self._rgb = mujoco.Renderer(model, RGB_SIZE, RGB_SIZE)
            self._renderers.append(self._rgb)
        # Pixel ray directions in the camera frame for unit depth, per camera (fovy may differ).
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        self._rays = []
        for cid in self.cam_ids:
            f = (self.height / 2) / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
            rays = np.stack(
                [(u + 0.5 - self.width / 2) / f, -(v + 0.5 - self.height / 2) / f, -np.ones_like(u, float)],
                axis=-1,
            ).reshape(-1, 3)
            self._rays.append(rays)
        self._far = float(model.vis.map.zfar * model.stat.extent)

    @staticmethod
    def _camera_id(model: mujoco.MjModel, cam: str | int) -> int:
        if isinstance(cam, str):
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            if cid < 0:
                names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
                raise ValueError(f"no camera named {cam!r} in the model; it has {names}")
            return cid
        cid = int(cam)
        if not 0 <= cid < model.ncam:
            raise ValueError(f"camera id {cid} out of range: the model has {model.ncam} cameras (ids 0..{model.ncam - 1})")
        return cid

    def depth(self, data: mujoco.MjData, index: int = 0) -> np.ndarray:
        """Metric depth (H, W) float32 along the optical axis of camera ``index``."""
        self._depth.update_scene(data, camera=self.cam_ids[index])
        return self._depth.render()

    def world_points(self, data: mujoco.MjData) -> np.ndarray:
        """All back-projected points of all cameras inside the workspace box, (M, 3) float64."""
        parts = []
        for k, cid in enumerate(self.cam_ids):
            d = self.depth(data, k).reshape(-1).astype(np.float64)
            keep = d < 0.99 * self._far  # background pixels sit on the far plane
            p_cam = self._rays[k][keep] * d[keep, None]
            p = p_cam @ data.cam_xmat[cid].reshape(3, 3).T + data.cam_xpos[cid]
            inside = np.all((p >= self.lo) & (p <= self.hi), axis=1)
            parts.append(p[inside])
        return np.concatenate(parts, axis=0)

    def points(self, data: mujoco.MjData) -> np.ndarray:
        """The observation point cloud: (num_points, 3) float32, world frame, inside the workspace."""
        p = self.world_points(data)
        if len(p) == 0:
            return np.tile(self._center, (self.num_points, 1))
        out = p[farthest_point_indices(p, self.num_points)].astype(np.float32)
        # float32 rounding may step a hair outside the box: clip keeps the contract exact.
        return np.clip(out, self.lo.astype(np.float32), self.hi.astype(np.float32))

    def rgb(self, data: mujoco.MjData, index: int = 0) -> np.ndarray:
        """RGB image (84, 84, 3) uint8 from camera ``index``; needs ``rgb=True``."""
        if self._rgb is None:
            raise RuntimeError("this PointCloudCamera was made with rgb=False; make it with rgb=True to get images")
        self._rgb.update_scene(data, camera=self.cam_ids[index])
        return self._rgb.render().copy()

    def close(self) -> None:
        """Free the GL contexts. Safe to call twice."""
        for r in self._renderers:
            r.close()
        self._renderers = []
        self._rgb = None

    def __enter__(self) -> "PointCloudCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
