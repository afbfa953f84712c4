"""Render a heuristic-planner rollout on one terrain to MP4, plus a frame strip PNG (issue 4, section 5).

    python -m mjx_loco.video [--family slopes] [--steps 300] [--out runs/video] [--strip docs/walk_strip.png]

The rollout runs in MJX (LocoEnv + HeuristicPlanner, one env, one frame per policy step = 33 fps);
frames are drawn by MuJoCo's renderer (`mujoco.Renderer`) on a MuJoCo C model that carries that env's
terrain as its heightfield, with a camera following the base. MP4 via OpenCV's VideoWriter ('mp4v').

OpenGL backend. MUJOCO_GL must name it before mujoco is imported, so this module imports mujoco (and
everything that imports it) only after `select_gl()` has probed the candidates, each in a subprocess
that opens a 16x16 mujoco.Renderer: MUJOCO_GL if the user set it, else egl then osmesa. EGL works on
an NVIDIA host (the driver's libEGL_nvidia) and on a CPU with Mesa's libegl-mesa0 (software,
llvmpipe); OSMesa needs Debian's libosmesa6. When none works, the command stops with one line naming
what failed and what to install (RenderUnavailable, exit 2), before the rollout is computed.
"""
from __future__ import annotations

import argparse
import ctypes.util
import os
import subprocess
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from mjx_loco.common import UsageError, check, cli_main, prepare_run_dir, write_json

GL_BACKENDS = ("egl", "osmesa")          # tried in this order when MUJOCO_GL is unset
VALID_GL = ("egl", "osmesa", "glfw")
INSTALL_HINT = {
    "egl": "EGL: on an NVIDIA host the driver's libEGL_nvidia.so.0 (+ libegl1), on a CPU "
           "`apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri`",
    "osmesa": "OSMesa: `apt-get install -y libosmesa6`",
    "glfw": "GLFW needs a display (X11/Wayland); use egl or osmesa headless",
}
_PROBE = ("import mujoco\n"
          "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
          "r = mujoco.Renderer(m, 16, 16)\n"
          "d = mujoco.MjData(m); mujoco.mj_forward(m, d); r.update_scene(d); r.render(); r.close()\n")


class RenderUnavailable(UsageError):
    """No OpenGL backend can open a mujoco.Renderer here (printed as one line, exit status 2)."""


def probe_gl(backend: str, timeout: float = 120.0) -> str | None:
    """None if a 16x16 mujoco.Renderer works with MUJOCO_GL=backend (in a fresh process), else why not."""
    lib = {"egl": "EGL", "osmesa": "OSMesa"}.get(backend)
    if lib and ctypes.util.find_library(lib) is None:
        return f"lib{lib}.so not found"
    env = {**os.environ, "MUJOCO_GL": backend}
    env.pop("PYOPENGL_PLATFORM", None)   # mujoco's egl/osmesa modules set it from MUJOCO_GL
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"probe timed out after {timeout:.0f} s"
    if p.returncode == 0:
        return None
    lines = [ln.strip() for ln in (p.stderr or p.stdout).splitlines() if ln.strip()]
    return lines[-1][:200] if lines else f"exit status {p.returncode}"


def select_gl(candidates: Sequence[str] | None = None) -> str:
    """Pick the GL backend, set MUJOCO_GL and return it; RenderUnavailable when none works.

    candidates: default [MUJOCO_GL] if the user set it, else GL_BACKENDS. If mujoco is already
    imported in this process the choice is fixed: MUJOCO_GL must then have been set before.
    """
    user = os.environ.get("MUJOCO_GL", "").strip().lower()
    if user:
        check(user in VALID_GL, f"MUJOCO_GL={user!r}; allowed: {', '.join(VALID_GL)} (or unset: try egl, then osmesa)")
    if "mujoco" in sys.modules:
        if not user:
            raise RenderUnavailable("mujoco was imported before MUJOCO_GL was set; set MUJOCO_GL=egl or osmesa "
                                    "before importing mujoco (or run `python -m mjx_loco.video`)")
        cands = [user]
    else:
        cands = list(candidates) if candidates is not None else ([user] if user else list(GL_BACKENDS))
    why = {}
    for b in cands:
        err = probe_gl(b)
        if err is None:
            os.environ["MUJOCO_GL"] = b
            return b
        why[b] = err
    raise RenderUnavailable("no OpenGL backend for mujoco.Renderer: " + "; ".join(
        f"MUJOCO_GL={b} failed ({e})" for b, e in why.items()) + ". Install one: " + "; ".join(
        INSTALL_HINT[b] for b in why) + ", then retry (or set MUJOCO_GL to the one you installed)")


# ---------------------------------------------------------------- rollout and rendering
# (mujoco and everything importing it are imported inside the functions, after select_gl)

def families() -> tuple:
    from mjx_loco import terrain as T
    return ("flat",) + tuple(T.FAMILIES)


def rollout(family: str, steps: int, speed: float, seed: int = 0):
    """(heights (ny, nx), qpos (steps+1, nq), first terminated step or None, env), all numpy but env."""
    import jax
    import jax.numpy as jnp

    from mjx_loco import terrain as T
    from mjx_loco.env import EnvConfig, LocoEnv
    from mjx_loco.planner import HeuristicPlanner

    env = LocoEnv(EnvConfig(terrain_obs="none", vx_range=(speed, speed), vy_range=(0.0, 0.0),
                            episode_length=max(300, steps)))
    planner = HeuristicPlanner(env)
    kt, kr = jax.random.split(jax.random.PRNGKey(seed))
    if family == "flat":
        h, fam = jnp.zeros((env.tcfg.ny, env.tcfg.nx)), -1   # not a terrain.FAMILIES id
    else:
        fam = T.family_id(family)
        h = T.generate(kt, fam, env.tcfg)

    @jax.jit
    def run(key, h):
        st = env.reset_on_terrain(key, h, jnp.asarray(fam, jnp.int32))

        def body(st, _):
            st = env.step(st, planner(st.obs))
            return st, (st.data.qpos, st.metrics["terminated"])

        _, (qs, term) = jax.lax.scan(body, st, None, length=steps)
        return jnp.concatenate([st.data.qpos[None], qs]), term

    qs, term = jax.device_get(run(kr, h))
    fell = np.nonzero(np.asarray(term) > 0)[0]
    return np.asarray(h), np.asarray(qs), (int(fell[0]) + 1 if fell.size else None), env


def render(heights: np.ndarray, qpos: np.ndarray, env, height: int = 360, width: int = 640,
           stop: int | None = None) -> np.ndarray:
    """RGB frames (n, height, width, 3) uint8 of the poses qpos (n, nq) on the terrain `heights`
    (ny, nx), camera following the base. env: the LocoEnv the rollout ran in (terrain grid, model)."""
    if "mujoco" not in sys.modules or not os.environ.get("MUJOCO_GL"):
        select_gl()
    import mujoco

    from mjx_loco import robot as R
    from mjx_loco.env import _terrain_hfield_spec   # the env's own hfield placement

    m = R.load_model(_terrain_hfield_spec(env.tcfg), closed_chain=env.cfg.closed_chain, heights=heights)
    d = mujoco.MjData(m)
    # relief shading: tilt the sun (the model's light points straight down) and soften the headlight
    m.light_dir[:] = np.array([0.35, 0.25, -1.0]) / np.linalg.norm([0.35, 0.25, -1.0])
    m.vis.headlight.ambient[:] = (0.35, 0.35, 0.35)
    m.vis.headlight.diffuse[:] = (0.45, 0.45, 0.45)
    tg = env.info.terrain_geom
    m.geom_matid[tg] = -1
    m.geom_rgba[tg] = (0.62, 0.68, 0.58, 1.0)
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = 3.2, 135.0, -18.0
    try:
        renderer = mujoco.Renderer(m, height, width)
    except Exception as e:   # the GL context could not be made after all
        raise RenderUnavailable(f"mujoco.Renderer failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: "
                                f"{str(e).splitlines()[0][:200]}") from e
    frames = []
    try:
        n = len(qpos) if stop is None else min(len(qpos), stop + 15)   # a half second after a fall
        for q in qpos[:n]:
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            cam.lookat[:] = (q[0], q[1], max(q[2] - 0.4, 0.3))
            renderer.update_scene(d, camera=cam)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()   # else its __del__ prints a ctypes error at exit (platform.md)
    return np.stack(frames)


def write_mp4(path: Path, frames: np.ndarray, fps: float) -> None:
    import cv2

    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    check(vw.isOpened(), f"OpenCV cannot open {str(path)!r} for writing (mp4v)")
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))   # RGB -> BGR
    vw.release()


def frame_strip(frames: np.ndarray, n: int = 6, scale: float = 0.5) -> np.ndarray:
    """n frames evenly spaced over the rollout, side by side, scaled (RGB)."""
    import cv2

    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    tiles = [cv2.resize(frames[i], None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for i in idx]
    return np.concatenate(tiles, axis=1)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    import cv2

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    check(cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])), f"cannot write {str(path)!r}")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mjx_loco.video", description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", default="slopes", help="terrain: flat or a mjx_loco.terrain family")
    ap.add_argument("--steps", type=int, default=300, help="policy steps (33 Hz; 300 = 9 s)")
    ap.add_argument("--speed", type=float, default=0.5, help="commanded forward speed, m/s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="640x360", help="WIDTHxHEIGHT")
    ap.add_argument("--out", default="runs/video")
    ap.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    ap.add_argument("--strip", default=None, help="also write the frame strip here (e.g. docs/walk_strip.png)")
    ap.add_argument("--strip-frames", type=int, default=6)
    args = ap.parse_args(argv)
    check(args.steps >= 1, f"--steps {args.steps} must be >= 1")
    check(args.strip_frames >= 1, f"--strip-frames {args.strip_frames} must be >= 1")
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        width = height = 0
    check(width >= 16 and height >= 16, f"--size {args.size!r}: need WIDTHxHEIGHT, e.g. 640x360")
    gl = select_gl()   # before the rollout (and before mujoco is imported): fail fast, in one line
    fams = families()
    check(args.family in fams, f"unknown family {args.family!r}; allowed: {', '.join(fams)}")
    out = prepare_run_dir(args.out, force=args.force)
    print(f"rollout: {args.family}, {args.steps} policy steps at {args.speed} m/s (MUJOCO_GL={gl})", flush=True)
    h, qs, fell, env = rollout(args.family, args.steps, args.speed, args.seed)
    frames = render(h, qs, env, height, width, stop=fell)
    fps = 1.0 / env.cfg.policy_dt
    write_mp4(out / "walk.mp4", frames, fps)
    strip = frame_strip(frames, args.strip_frames)
    write_png(out / "strip.png", strip)
    if args.strip:
        write_png(args.strip, strip)
    last = min(len(qs) - 1, fell if fell is not None else len(qs) - 1)
    meta = {"family": args.family, "steps": args.steps, "speed": args.speed, "seed": args.seed, "gl": gl,
            "frames": int(len(frames)), "fps": fps, "size": [width, height], "fell_at_step": fell,
            "distance_m": float(qs[last, 0] - qs[0, 0])}
    write_json(out / "video.json", meta)
    print(f"wrote {out / 'walk.mp4'} ({len(frames)} frames, {fps:.1f} fps), {out / 'strip.png'}"
          + (f", {args.strip}" if args.strip else "") + (f"; fell at step {fell}" if fell else ""), flush=True)


if __name__ == "__main__":
    raise SystemExit(cli_main(main)())
