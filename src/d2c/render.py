"""Headless video of a policy's rollout (``d2c render``): GIF or MP4.

The rollout is :func:`d2c.evaluate.simulate` (the same noise model as the
evaluation: eps * u_max * w added to every control before clipping), so a
rendered run is one of the Monte-Carlo runs of ``d2c evaluate`` at that level
with that seed. Its controls are replayed physics step by physics step to draw
every (or every k-th) physics step, so the video is smooth and in real time.

The nominal trajectory (the noiseless open loop the feedback tracks) is drawn
as a translucent orange "ghost" when it helps, i.e. when there is noise (by
default; ``nominal=True/False`` forces it).

Rendering is offscreen with OpenGL through EGL (``MUJOCO_GL=egl``, which
rendering sets on Linux unless MUJOCO_GL is already set). On Debian/Ubuntu EGL needs
``libegl1`` and a driver, e.g. ``libegl-mesa0 libgl1-mesa-dri`` (software
rendering works). MP4 needs ``imageio-ffmpeg`` (a core dependency).

Camera: by default a free camera that frames the whole motion (every moving
geom along the run and the nominal, and the cost targets): from the side, or
from above for tasks with position targets (the swimmers); or a model camera
by name.
"""

from __future__ import annotations

import importlib
import errno
import io
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from d2c import fileio, resources
from d2c.evaluate import simulate
from d2c.policy import Policy
from d2c.system import FULL
from d2c.task import Task

FORMATS = (".gif", ".mp4")
GHOST_RGBA = (1.0, 0.35, 0.05, 0.45)


class RenderError(RuntimeError):
    """Rendering is not possible here; the message says what to install or set."""


def _free_camera(task: Task, states: np.ndarray) -> mujoco.MjvCamera:
    """A free camera framing every moving geom over ``states`` (and the cost targets)."""
    m = task.model
    d = mujoco.MjData(m)
    moving = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and m.body_weldid[m.geom_bodyid[g]] != 0]
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for x in states:
        d.qpos[:] = x[: m.nq]
        mujoco.mj_kinematics(m, d)
        for g in moving:
            r = min(float(m.geom_rbound[g]), 1.0) if m.geom_rbound[g] > 0 else 0.05
            lo = np.minimum(lo, d.geom_xpos[g] - r)
            hi = np.maximum(hi, d.geom_xpos[g] + r)
    for p in task.cost.positions:
        tgt = p.fixed_point  # None: a target that moves with its reference, or a direction
        if tgt is not None:
            lo, hi = np.minimum(lo, tgt - 0.05), np.maximum(hi, tgt + 0.05)
    if not np.all(np.isfinite(lo)):
        lo, hi = m.stat.center - m.stat.extent, m.stat.center + m.stat.extent
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = 0.5 * (lo + hi)
    # fixed position targets: planar navigation, seen from above (a target relative to a moving object,
    # e.g. a ball in a cup, or a direction says nothing about the plane: seen from the side)
    top_down = any(p.fixed_point is not None for p in task.cost.positions)
    half = 0.5 * (hi - lo)
    # Half-extent to fit: the larger of the two visible axes (x-y from above, x-z from the side).
    fit = max(half[0], half[1] if top_down else half[2], 0.1)
    fovy = np.deg2rad(float(m.vis.global_.fovy))
    cam.distance = 1.1 * fit / np.tan(fovy / 2.0) + (half[2] if top_down else half[1])
    cam.elevation, cam.azimuth = (-89.0, 90.0) if top_down else (-10.0, 90.0)
    return cam


def _camera(task: Task, states: np.ndarray, name: str | None):
    m = task.model
    names = [m.camera(i).name for i in range(m.ncam)]
    if name is None or name == "free":
        return _free_camera(task, states)
    if name not in names:
        raise ValueError(f"--camera {name!r}: the model has cameras {', '.join(map(repr, names)) or 'none'}, or use 'free'")
    return name


def _select_gl_backend() -> None:
    """Make ``mujoco.Renderer`` use the OpenGL back-end MUJOCO_GL names, EGL on Linux if unset.

    mujoco reads MUJOCO_GL once, when it is first imported, and binds its
    ``GLContext`` to that back-end (GLFW if unset, which needs a display). d2c
    does not set the variable at import, so mujoco has usually made that choice
    before a video is rendered; setting the variable here and re-running the
    choice (a reload of mujoco's gl_context module, which only reads the
    variable and binds ``GLContext``, looked up by each new Renderer) makes
    headless rendering work whatever was imported first. Call it before the
    first Renderer: a failed GLFW context spoils a later EGL one.
    """
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # another mujoco layout: the choice made at its import stands
        return
    wanted = os.environ.get("MUJOCO_GL", "").lower().strip()
    if getattr(gl_context, "_MUJOCO_GL", None) != wanted:
        try:
            importlib.reload(gl_context)
        except (ImportError, RuntimeError) as exc:  # e.g. an invalid MUJOCO_GL
            raise RenderError(f"cannot select the OpenGL back-end MUJOCO_GL={wanted!r} ({exc})") from None


def _steps(policy: Policy, replan: Any) -> int:
    """Control steps of a rendered run: the task's horizon, or the replanner's ``steps`` when it runs past it."""
    return policy.horizon if replan is None or replan.steps is None else replan.steps


def rollout_controls(task: Task, policy: Policy, noise: float, seed: int,
                     replan: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """One run at noise level ``noise``: controls (N, nu) and control-step states (N+1, nq+nv), N the task's
    horizon T or the replanner's ``steps``.

    replan: ReplanOptions to run the replanning controller (:mod:`d2c.replan`) instead of the policy's LQR.
    """
    rng = np.random.default_rng(seed)
    u_max = float(np.max(np.abs(policy.u_nominal)))
    w = rng.standard_normal((1, _steps(policy, replan), task.nu))  # (its first T steps' draws are the same for any N)
    scaled = noise * u_max * w
    if replan is not None:
        import dataclasses

        from d2c.replan import Replanner, run_episodes

        with task.system(nthread=1) as system:
            opts = dataclasses.replace(replan, noise_std=noise * u_max)
            ep = run_episodes(Replanner(task, policy, opts, system=system), scaled)
        if ep.diverged[0]:
            raise ValueError(f"the rollout at noise {noise:g} diverged; try a lower --noise or another --seed")
        return ep.u[0], ep.x[0]
    with task.system(nthread=1) as system:
        xs, _, diverged = simulate(system, policy, task.x0, scaled, feedback=True)
    if diverged[0]:
        raise ValueError(f"the rollout at noise {noise:g} diverged; try a lower --noise or another --seed")
    u = np.stack([policy.act(t, xs[:, t], scaled[:, t])[0] for t in range(policy.horizon)])
    return u, xs[0]


def render_frames(task: Task, policy: Policy, noise: float = 0.0, seed: int = 0, camera: str | None = None,
                  width: int = 480, height: int = 360, max_fps: float = 50.0, nominal: bool | None = None,
                  caption: bool = True, replan: Any = None) -> tuple[list[np.ndarray], float]:
    """Frames (H, W, 3 uint8) of one closed-loop run and the frame rate."""
    if width < 16 or height < 16 or width > 4096 or height > 4096:
        raise ValueError(f"frame size {width}x{height} must be between 16 and 4096 pixels per side")
    if not np.isfinite(noise) or noise < 0:
        raise ValueError(f"--noise must be a finite number >= 0, got {noise}")
    m = task.model
    show_nominal = noise > 0 if nominal is None else bool(nominal)
    dt = float(m.opt.timestep)
    stride = max(1, int(np.ceil((1.0 / dt) / max_fps)))
    fps = 1.0 / (dt * stride)
    # Every frame is held until the video is encoded: RGB, and its palette image for a GIF.
    n_frames = _steps(policy, replan) * task.substeps // stride + 2
    resources.require(resources.Estimate({"frames": 4 * n_frames * width * height}),
                      f"rendering {n_frames} frames of {width}x{height}", "--width and --height")
    u, xs = rollout_controls(task, policy, noise, seed, replan)

    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
    system = task.system(nthread=1)
    d, dn = mujoco.MjData(m), mujoco.MjData(m)
    for data in (d, dn):
        mujoco.mj_setState(m, data, system.full_state(task.x0), FULL)
        mujoco.mj_forward(m, data)
    cam = _camera(task, np.concatenate([xs, policy.x_nominal]), camera)
    _select_gl_backend()
    try:
        renderer = mujoco.Renderer(m, height=height, width=width)
    except Exception as exc:
        raise RenderError(
            f"cannot create an offscreen OpenGL context ({exc}); set MUJOCO_GL=egl and install EGL "
            "(Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)".replace("\n", " ")
        ) from None
    opt, pert = mujoco.MjvOption(), mujoco.MjvPerturb()
    frames: list[np.ndarray] = []

    def draw(t_sec: float) -> None:
        renderer.update_scene(d, camera=cam)
        scene = renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0  # a plain background: clearer, and GIFs compress
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        if show_nominal:
            start = scene.ngeom
            mujoco.mjv_addGeoms(m, dn, opt, pert, int(mujoco.mjtCatBit.mjCAT_DYNAMIC), scene)
            for i in range(start, scene.ngeom):
                scene.geoms[i].rgba[:] = GHOST_RGBA
        img = renderer.render().copy()
        if caption:
            img = _caption(img, f"t = {t_sec:.2f} s   noise {100 * noise:g} %" + ("   ghost: nominal" if show_nominal else ""))
        frames.append(img)

    try:
        k = 0
        draw(0.0)
        for t in range(u.shape[0]):
            d.ctrl[:] = u[t]
            for _ in range(task.substeps):
                mujoco.mj_step(m, d)
                if t < policy.horizon:  # the nominal ends at the task's horizon; its ghost stays there
                    dn.ctrl[:] = policy.u_nominal[t]
                    mujoco.mj_step(m, dn)
                k += 1
                if k % stride == 0:
                    draw(k * dt)
        if k % stride:
            draw(k * dt)
    finally:
        renderer.close()
        system.close()
    return frames, fps


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    draw.rectangle([0, 0, im.width, 14], fill=(0, 0, 0))
    draw.text((4, 2), text, fill=(255, 255, 255))
    return np.asarray(im)


def write_video(frames: list[np.ndarray], fps: float, out: str | Path) -> Path:
    """Write frames to a .gif or .mp4 file atomically."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"--out {out}: give a .gif or .mp4 file name")
    if not frames:
        raise ValueError("no frames to write")
    fileio.make_dirs(out.parent)
    if suffix == ".gif":
        from PIL import Image

        # One shared palette without dithering keeps the file small.
        palette = Image.fromarray(np.concatenate([frames[0], frames[len(frames) // 2], frames[-1]], axis=0)).quantize(
            colors=128, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        buf = io.BytesIO()
        images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(20, int(round(1000.0 / fps))), loop=0, optimize=False)
        fileio.write_bytes(out, buf.getvalue())
        return out
    try:
        import imageio.v2 as imageio  # noqa: F401  (availability: _write_mp4 imports it again)
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise RenderError("MP4 needs imageio and imageio-ffmpeg: pip install imageio imageio-ffmpeg (or write a .gif)") from None
    with fileio.writing(out):
        try:
            _write_mp4(frames, fps, out)
        except (OSError, RuntimeError) as exc:
            if isinstance(exc, OSError) and exc.errno in fileio.WRITE_ERRNOS:
                raise
            # ffmpeg (a subprocess, silenced: its lines would break the one-line error) fails
            # with a broken pipe whatever the reason; a full disk is the reason a user can fix.
            st = os.statvfs(out.parent)
            if st.f_bavail * st.f_frsize < 1 << 20:
                raise fileio.WriteError(out, errno.ENOSPC) from None
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RenderError(f"ffmpeg could not write {out} ({first}); write a .gif instead") from None
    return out


def _write_mp4(frames: list[np.ndarray], fps: float, out: Path) -> None:
    import imageio.v2 as imageio

    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".mp4", dir=out.parent)
    os.close(fd)
    try:
        # yuv420p needs even frame sizes; imageio resizes odd ones (macro_block_size=2).
        os.chmod(tmp, 0o666 & ~_umask())
        writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=7,
                                    pixelformat="yuv420p", macro_block_size=2, ffmpeg_log_level="quiet")
        try:
            for f in frames:
                writer.append_data(f)
        finally:
            writer.close()
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def render_run(task: Task, policy: Policy, out: str | Path, noise: float = 0.0, seed: int = 0,
               camera: str | None = None, width: int = 480, height: int = 360, nominal: bool | None = None,
               replan: Any = None) -> dict:
    """Render one run of ``policy`` on ``task`` to ``out`` (.gif or .mp4)."""
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"--out {out}: give a .gif or .mp4 file name")
    max_fps = 25.0 if out.suffix.lower() == ".gif" else 50.0
    frames, fps = render_frames(task, policy, noise, seed, camera, width, height, max_fps=max_fps, nominal=nominal,
                                replan=replan)
    write_video(frames, fps, out)
    return {"frames": len(frames), "fps": fps, "seconds": len(frames) / fps, "out": str(out)}
