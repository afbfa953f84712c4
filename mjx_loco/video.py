"""Render a heuristic-planner rollout on one terrain to MP4, plus a frame strip PNG.

    MUJOCO_GL=osmesa python -m mjx_loco.video --family slopes --out runs/video --strip docs/walk_strip.png

The rollout runs in MJX (LocoEnv + HeuristicPlanner, one env, one frame per policy step = 33 fps);
frames are drawn by MuJoCo's renderer (`mujoco.Renderer`) on a MuJoCo C model that carries that env's
terrain as its heightfield, with a camera following the base. MP4 via OpenCV's VideoWriter ('mp4v').
MUJOCO_GL must name the GL backend before mujoco is imported: egl on a GPU host, osmesa on a CPU
(Debian's libosmesa6; `make video` installs it when missing). If unset we pick egl when nvidia-smi
exists, osmesa otherwise.
"""
from __future__ import annotations

import os
import shutil

os.environ.setdefault("MUJOCO_GL", "egl" if shutil.which("nvidia-smi") else "osmesa")

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Sequence  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjx_loco import robot as R  # noqa: E402
from mjx_loco import terrain as T  # noqa: E402
from mjx_loco.common import check, cli_main, prepare_run_dir, write_json  # noqa: E402
from mjx_loco.env import EnvConfig, LocoEnv, _terrain_hfield_spec  # noqa: E402
from mjx_loco.planner import HeuristicPlanner  # noqa: E402

FAMILIES = ("flat",) + T.FAMILIES


def rollout(family: str, steps: int, speed: float, seed: int = 0):
    """(heights (ny, nx) numpy, qpos (steps+1, nq) numpy, done step or None, env)."""
    env = LocoEnv(EnvConfig(terrain_obs="none", vx_range=(speed, speed), vy_range=(0.0, 0.0),
                            episode_length=max(300, steps)))
    planner = HeuristicPlanner(env)
    kt, kr = jax.random.split(jax.random.PRNGKey(seed))
    if family == "flat":
        h = jnp.zeros((env.tcfg.ny, env.tcfg.nx))
        fam = -1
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


def render(heights: np.ndarray, qpos: np.ndarray, env: LocoEnv, height: int = 360, width: int = 640,
           stop: int | None = None) -> np.ndarray:
    """RGB frames (n, height, width, 3) uint8 of the rollout, camera following the base."""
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
    renderer = mujoco.Renderer(m, height, width)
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
        renderer.close()
    return np.stack(frames)


def write_mp4(path: Path, frames: np.ndarray, fps: float) -> None:
    import cv2

    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    check(vw.isOpened(), f"OpenCV cannot open {str(path)!r} for writing (mp4v)")
    for f in frames:
        vw.write(f[..., ::-1])   # RGB -> BGR
    vw.release()


def frame_strip(frames: np.ndarray, n: int = 6, scale: float = 0.5) -> np.ndarray:
    import cv2

    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    tiles = [cv2.resize(frames[i], None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for i in idx]
    return np.concatenate(tiles, axis=1)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mjx_loco.video", description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", default="slopes", help="terrain: " + ", ".join(FAMILIES))
    ap.add_argument("--steps", type=int, default=300, help="policy steps (33 Hz; 300 = 9 s)")
    ap.add_argument("--speed", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="640x360", help="WIDTHxHEIGHT")
    ap.add_argument("--out", default="runs/video")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--strip", default=None, help="also write the frame strip here (e.g. docs/walk_strip.png)")
    args = ap.parse_args(argv)
    check(args.family in FAMILIES, f"unknown family {args.family!r}; allowed: {', '.join(FAMILIES)}")
    check(args.steps >= 1, f"--steps {args.steps} must be >= 1")
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        width = height = 0
    check(width >= 16 and height >= 16, f"--size {args.size!r}: need WIDTHxHEIGHT, e.g. 640x360")
    out = prepare_run_dir(args.out, force=args.force)
    print(f"rollout: {args.family}, {args.steps} policy steps at {args.speed} m/s (MUJOCO_GL={os.environ['MUJOCO_GL']})")
    h, qs, fell, env = rollout(args.family, args.steps, args.speed, args.seed)
    frames = render(h, qs, env, height, width, stop=fell)
    fps = 1.0 / env.cfg.policy_dt
    import cv2

    write_mp4(out / "walk.mp4", frames, fps)
    strip = frame_strip(frames)
    cv2.imwrite(str(out / "strip.png"), strip[..., ::-1])
    if args.strip:
        Path(args.strip).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(args.strip, strip[..., ::-1])
    meta = {"family": args.family, "steps": args.steps, "speed": args.speed, "seed": args.seed,
            "frames": int(len(frames)), "fps": fps, "fell_at_step": fell,
            "distance_m": float(qs[min(len(qs) - 1, fell or len(qs) - 1), 0] - qs[0, 0])}
    write_json(out / "video.json", meta)
    print(f"wrote {out / 'walk.mp4'} ({len(frames)} frames, {fps:.1f} fps), {out / 'strip.png'}"
          + (f", {args.strip}" if args.strip else "") + (f"; fell at step {fell}" if fell else ""))


if __name__ == "__main__":
    raise SystemExit(cli_main(main)())
