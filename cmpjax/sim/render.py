"""Rendered clips of trials: MuJoCo's offscreen renderer over a trial's logged scene positions
(``rollout(..., log_qpos=True)``), with the commanded stiffness ellipsoid and the sensed force
drawn at the TCP, written as an animated GIF (Pillow).

OpenGL comes from ``MUJOCO_GL`` (``egl``: a GPU machine's driver, or Mesa's software EGL on a CPU
machine; ``osmesa``: Debian's ``libosmesa6``; ``glfw``: a display). Unset and without a display,
rendering here uses EGL: MuJoCo picks its GL platform when it is first imported (GLFW by default),
so :func:`gl_unavailable` switches its renderer's context class to EGL before the first renderer
is made, and says why rendering cannot run, so callers skip clips with one line instead of crashing.
"""
from __future__ import annotations

import functools
import io
import os

import mujoco
import numpy as np

from cmpjax.io.runs import atomic_write_bytes

def _headless_context() -> None:
    """Without a display and with ``MUJOCO_GL`` unset, make MuJoCo's renderers use EGL."""
    if os.environ.get("DISPLAY") or os.environ.get("MUJOCO_GL"):
        return
    from mujoco.rendering.classic import gl_context
    from mujoco.egl import GLContext
    gl_context.GLContext = GLContext


@functools.lru_cache(maxsize=None)
def gl_unavailable() -> str | None:
    """None when an offscreen MuJoCo renderer can be made here, else the reason (one line); probed once."""
    try:
        _headless_context()
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
        mujoco.Renderer(m, 8, 8).close()
        return None
    except Exception as e:  # noqa: BLE001 -- any GL failure means: no clips on this machine
        return (f"no OpenGL for MuJoCo's renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')}: "
                f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})")


def _add_geom(scene, **kw):
    if scene.ngeom >= scene.maxgeom:
        return None
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, kw.pop("type"), np.asarray(kw.pop("size", np.zeros(3)), np.float64),
                        np.asarray(kw.pop("pos", np.zeros(3)), np.float64),
                        np.asarray(kw.pop("mat", np.eye(3)), np.float64).reshape(9),
                        np.asarray(kw.pop("rgba"), np.float32))
    scene.ngeom += 1
    return g


def render_frames(model: mujoco.MjModel, qpos, *, tcp_pos=None, stiffness=None, force=None, width: int = 320,
                  height: int = 240, k_scale: float | None = None, f_scale: float = 0.01,
                  azimuth: float = 140.0, elevation: float = -25.0, distance: float = 1.1) -> list[np.ndarray]:
    """RGB frames ``(H, W, 3) uint8`` of the scene at positions ``qpos (T, nq)``.

    Args:
      tcp_pos: ``(T, 3)`` TCP positions [m] (or ``(T, A, 3)``, one per arm): where the overlays
        sit and what the camera looks at.
      stiffness: ``(T, 3, 3)`` (or ``(T, A, 3, 3)``) commanded translational stiffness [N/m]: an
        ellipsoid with semi-axes along its eigenvectors, ``0.06 m * k_i / k_scale`` (``k_scale``: the
        trial's largest eigenvalue).
      force: ``(T, 3)`` (or ``(T, A, 3)``) sensed force on the robot [N]: an arrow from the TCP,
        ``f_scale`` m per N.
    """
    qpos = np.asarray(qpos, np.float64)
    arms = lambda x, tail: None if x is None else np.asarray(x, float).reshape((qpos.shape[0], -1) + tail)
    tcp_pos, stiffness, force = arms(tcp_pos, (3,)), arms(stiffness, (3, 3)), arms(force, (3,))
    d = mujoco.MjData(model)
    r = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.azimuth, cam.elevation, cam.distance = azimuth, elevation, distance
    look = tcp_pos.reshape(-1, 3).mean(0) if tcp_pos is not None else None
    if stiffness is not None and k_scale is None:
        k_scale = float(np.max(np.linalg.eigvalsh(stiffness))) or 1.0
    frames = []
    try:
        for t in range(qpos.shape[0]):
            d.qpos[:] = qpos[t]
            mujoco.mj_forward(model, d)
            if look is not None:
                cam.lookat[:] = look
            r.update_scene(d, camera=cam)
            for a in range(0 if tcp_pos is None else tcp_pos.shape[1]):
                if stiffness is not None:
                    w, V = np.linalg.eigh(stiffness[t, a])
                    V = V * np.sign(np.linalg.det(V))
                    _add_geom(r.scene, type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=0.06 * np.maximum(w, 0) / k_scale + 1e-3,
                              pos=tcp_pos[t, a], mat=V, rgba=[0.2, 0.5, 1.0, 0.35])
                if force is not None:
                    g = _add_geom(r.scene, type=mujoco.mjtGeom.mjGEOM_ARROW, rgba=[1.0, 0.2, 0.1, 1.0])
                    if g is not None:
                        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, 0.006, tcp_pos[t, a],
                                             tcp_pos[t, a] + f_scale * force[t, a])
            frames.append(r.render().copy())
    finally:
        r.close()
    return frames


def write_gif(frames: list[np.ndarray], path: str, fps: float) -> None:
    """Animated GIF of ``frames`` at ``fps``, written atomically."""
    from PIL import Image
    imgs = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=int(round(1000 / fps)), loop=0)
    atomic_write_bytes(path, buf.getvalue())


def write_clip(model: mujoco.MjModel, path: str, log_dt: float, qpos, tcp_pos=None, stiffness=None, force=None,
               *, every: int = 2, **kw) -> str | None:
    """Real-time GIF of one trial logged every ``log_dt`` s (``qpos (T, nq)``, optional overlays as in
    :func:`render_frames`; one frame per ``every`` log entries). Returns ``path``, or None when
    there is no GL here (the caller reports :func:`gl_unavailable`)."""
    if qpos is None:
        raise ValueError("the trial logged no qpos: run its rollout with rollout(..., log_qpos=True)")
    if gl_unavailable():
        return None
    sl = slice(None, None, every)
    cut = lambda a: None if a is None else np.asarray(a)[sl]
    frames = render_frames(model, cut(qpos), tcp_pos=cut(tcp_pos), stiffness=cut(stiffness), force=cut(force), **kw)
    write_gif(frames, path, fps=1.0 / (every * log_dt))
    return path


def play(model: mujoco.MjModel, qpos, log_dt: float) -> None:
    """Play a trial's ``qpos (T, nq)`` back in MuJoCo's interactive viewer at real time (needs a
    display: ``ValueError`` without one); returns when the window closes or the trial ends."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ValueError("--viewer needs a display (DISPLAY is unset); the clip (.gif) shows the trial instead")
    import time
    import mujoco.viewer
    d = mujoco.MjData(model)
    with mujoco.viewer.launch_passive(model, d) as v:
        for q in np.asarray(qpos, np.float64):
            if not v.is_running():
                break
            d.qpos[:] = q
            mujoco.mj_forward(model, d)
            v.sync()
            time.sleep(log_dt)
