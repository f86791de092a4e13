"""python -m mjxevo.render RUN_DIR: a headless video and a still of a body on its terrain.

    python -m mjxevo.render study/hills-b30/c4-s0 --best --out best.mp4 --png still.png
    python -m mjxevo.render study/hills-b30/c4-s0 --individual 1234 --out ind.gif --duration 10

Everything comes from the run's database: the config (meta 'config'), the body (the
individual's genotype) and its controller (its learned_params, i.e. its best learning
sample).  The body is simulated with MuJoCo C exactly as `mjxevo.sim.backends.cpu.rollout` does
(`mjxevo.sim.backends.cpu.rollout` with an observer: each 20 Hz control tick: touch, `control_step`, ctrl, mj_step
substeps) and one frame is rendered per control tick (20 fps) by `mujoco.Renderer`,
with a camera tracking the core, on a checker ground of 0.5-m squares (the terrain's
looks only), each frame captioned with the simulated time and the distance walked.

OpenGL: MUJOCO_GL is used when set; otherwise 'egl' with an NVIDIA GPU, else 'osmesa' when
libOSMesa is installed (Debian: ``apt-get install -y libosmesa6``), else 'egl' (Mesa's EGL
renders on the CPU too).  It must be chosen before mujoco is imported, so this module sets
it at import time.

Video: ``.mp4`` (or any ffmpeg format) needs imageio + imageio-ffmpeg
(``pip install 'mjxevo[render]'``); without them the video falls back to an animated GIF
next to it (Pillow), and without Pillow to a folder of PNG frames.  ``.gif`` asks for a GIF.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
from pathlib import Path


def choose_gl() -> str:
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if os.path.exists("/dev/nvidia0") or os.path.exists("/proc/driver/nvidia"):
        return "egl"
    if ctypes.util.find_library("OSMesa"):
        return "osmesa"
    return "egl"


if "mujoco" not in sys.modules:
    os.environ["MUJOCO_GL"] = choose_gl()
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    elif os.environ["MUJOCO_GL"] == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sqlite3  # noqa: E402
import zlib  # noqa: E402

import mujoco  # noqa: E402  (after MUJOCO_GL is chosen above)
import numpy as np  # noqa: E402

from mjxevo import config as C  # noqa: E402
from mjxevo.body.genotype import Body  # noqa: E402
from mjxevo.body.mjcf import body_to_mjcf  # noqa: E402
from mjxevo.control import hinge_genes  # noqa: E402
from mjxevo.run import UsageError, check_output_file  # noqa: E402  (one kind of bad-input error for every command)
from mjxevo.sim.backends.cpu import CpuJob, rollout  # noqa: E402

EXIT_USAGE = 2


# ---- from the database ------------------------------------------------------------------------


def load_individual(run_dir: Path, individual_id: int | None = None) -> tuple[dict, dict]:
    """(run config dict, individuals row) of an individual, or of the run's fittest one."""
    db = Path(run_dir) / "run.sqlite"
    if not db.exists():
        raise UsageError(f"{run_dir}: no run.sqlite (give a run folder such as study/hills-b30/c1-s0)")
    try:
        conn = sqlite3.connect(f"file:{db.absolute()}?mode=ro", uri=True, timeout=10)
        conn.row_factory = sqlite3.Row
        meta = conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()
        if individual_id is None:
            row = conn.execute("SELECT * FROM individuals WHERE fitness IS NOT NULL ORDER BY fitness DESC, id ASC LIMIT 1").fetchone()
        else:
            row = conn.execute("SELECT * FROM individuals WHERE id = ?", (int(individual_id),)).fetchone()
        conn.close()
    except sqlite3.Error as e:
        raise UsageError(f"{db}: not a readable run database ({e})") from None
    if meta is None:
        raise UsageError(f"{db}: no 'config' in meta")
    if row is None:
        raise UsageError(f"{db}: no individual {individual_id}" if individual_id is not None else f"{db}: no evaluated individual yet")
    return json.loads(meta[0]), dict(row)


def build_scene(config: dict, row: dict):
    """(MJCF xml, per-hinge genes [h, 5], neighbours [h, h], ControlConfig, FitnessConfig, joint range)."""
    body_cfg = C.from_dict(C.BodyConfig, config["body"])
    terrain = C.from_dict(C.TerrainConfig, config["terrain"])
    control = C.from_dict(C.ControlConfig, config["control"])
    fitness = C.from_dict(C.FitnessConfig, config["fitness"])
    physics = C.physics_preset(config["physics"])
    body = Body.from_json(row["genotype"])
    learned = np.asarray(json.loads(row["learned_params"]) if isinstance(row["learned_params"], str) else row["learned_params"], dtype=float)
    xml = body_to_mjcf(body, body_cfg, terrain, physics, fitness.spawn_clearance)
    genes = hinge_genes(body, learned, control.genes_per_set)
    return xml, genes, body.neighbour_matrix(control.neighbour_distance), control, fitness, body_cfg.geometry.joint_range


# ---- simulate and render ------------------------------------------------------------------------


CHECKER_SQUARE = 0.5  # m: edge of one ground square, the scale a viewer reads distances by
_CHECKER_RGB = ((0.78, 0.80, 0.74), (0.45, 0.55, 0.45))


def scenic_model(xml: str):
    """The body's MjModel with a checker ground (squares of CHECKER_SQUARE m on the plane, the
    ridges and the heightfield) instead of a uniform one, so that scale and motion show.
    Only the looks of the world's geoms change: the physics is that of ``xml``."""
    spec = mujoco.MjSpec.from_string(xml)
    tex = spec.add_texture(name="mjxevo_checker", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                           width=64, height=64, rgb1=list(_CHECKER_RGB[0]), rgb2=list(_CHECKER_RGB[1]))
    mat = spec.add_material(name="mjxevo_ground", texrepeat=[1 / (2 * CHECKER_SQUARE)] * 2, texuniform=True)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    for geom in spec.worldbody.geoms:  # the terrain: every geom of the world body itself
        geom.material = mat.name
        geom.rgba = [1, 1, 1, 1]
    return spec.compile()


def caption(t: float, walked: float) -> str:
    """The text on every frame: simulated time and the distance walked (the fitness: x of
    the core minus its start)."""
    return f"t {t:5.2f} s   walked {walked:+.2f} m   squares {CHECKER_SQUARE:g} m"


def draw_caption(frame: np.ndarray, text: str) -> np.ndarray:
    """``frame`` with ``text`` on a dark band at the top (Pillow; unchanged without it)."""
    try:
        from PIL import Image, ImageDraw, ImageFont  # optional (mjxevo[render]): loaded late on purpose, only for captions
    except ImportError:
        return frame
    h = frame.shape[0]
    size = max(9, h // 24)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        font = ImageFont.load_default()
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    band = int(size * 1.6)
    draw.rectangle([0, 0, frame.shape[1], band], fill=(20, 20, 20))
    draw.text((max(2, size // 2), (band - size) // 2), text, fill=(255, 255, 255), font=font)
    return np.asarray(image)


def simulate_frames(xml: str, genes, neighbours, control, fitness_cfg, joint_range: float, duration: float | None = None,
                    width: int = 640, height: int = 480, every: int = 1, distance: float = 1.6, captions: bool = True):
    """Frames [n, H, W, 3] uint8 (one per ``every`` control ticks, the first before any step),
    the replayed fitness and the frames' captions.

    The camera tracks the core (body b0); the ground is a checker of CHECKER_SQUARE m; each
    frame carries `caption` (time, distance walked) unless ``captions`` is off."""
    if duration is not None:
        control = dataclasses.replace(control, duration=float(duration))
    m = scenic_model(xml)
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "b0")
    cam.distance, cam.azimuth, cam.elevation = distance, 115.0, -25.0
    frames = []
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0  # hide the touch-sensor boxes
    renderer = mujoco.Renderer(m, height, width)
    try:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False  # software GL draws shadow acne
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

        start_x, texts = [], []

        def grab(tick, d):
            if tick < 0:
                start_x.append(float(d.qpos[0]))
            if (tick + 1) % every:
                return
            renderer.update_scene(d, camera=cam, scene_option=opt)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            frame = renderer.render().copy()
            texts.append(caption((tick + 1) * control.control_dt, float(d.qpos[0]) - start_x[0]))
            frames.append(draw_caption(frame, texts[-1]) if captions else frame)

        # The same closed loop the MuJoCo C backend evaluates, with a frame every `every` ticks.
        result = rollout(CpuJob(xml, np.asarray(genes, float), np.asarray(neighbours, bool)), control, fitness_cfg, joint_range, model=m, observer=grab)
    finally:
        renderer.close()  # explicitly: OSMesa's context must not be freed at interpreter exit
    return np.stack(frames), result.fitness, texts


# ---- writing images -----------------------------------------------------------------------------


def write_png(path: Path, image: np.ndarray) -> None:
    """An RGB uint8 image as PNG with zlib only (no imaging library needed)."""
    h, w, _ = image.shape
    raw = b"".join(b"\x00" + image[y].astype(np.uint8).tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + tag + data + zlib.crc32(tag + data).to_bytes(4, "big")

    header = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_video(path: Path, frames: np.ndarray, fps: float) -> Path:
    """Write frames; returns the path actually written (a fallback may change it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() != ".gif":
        try:
            import imageio.v2 as iio  # optional (mjxevo[render]): loaded late on purpose, only for a video
            import imageio_ffmpeg  # noqa: F401  (the writer below needs its ffmpeg binary)

            with iio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8, pixelformat="yuv420p") as w:
                for f in frames:
                    w.append_data(f)
            return path
        except ImportError:
            print(f"warning: imageio / imageio-ffmpeg not installed (pip install 'mjxevo[render]'): writing a GIF instead of {path.name}", file=sys.stderr)
            path = path.with_suffix(".gif")
    try:
        from PIL import Image  # optional (mjxevo[render]): loaded late on purpose, only for a GIF

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
        return path
    except ImportError:
        folder = path.with_suffix("")
        folder = folder.with_name(folder.name + "_frames")
        folder.mkdir(parents=True, exist_ok=True)
        print(f"warning: neither imageio-ffmpeg nor Pillow installed: writing PNG frames to {folder}/", file=sys.stderr)
        for i, f in enumerate(frames):
            write_png(folder / f"frame_{i:05d}.png", f)
        return folder


def render(run_dir: Path, out: Path | None = None, png: Path | None = None, individual: int | None = None,
           duration: float | None = None, width: int = 640, height: int = 480, still_time: float | None = None) -> dict:
    config, row = load_individual(run_dir, individual)
    xml, genes, neighbours, control, fitness_cfg, joint_range = build_scene(config, row)
    frames, fit, texts = simulate_frames(xml, genes, neighbours, control, fitness_cfg, joint_range, duration, width, height)
    fps = 1.0 / control.control_dt
    info = {"run": str(run_dir), "individual_id": int(row["id"]), "generation": int(row["generation"]),
            "stored_fitness": row["fitness"], "replayed_fitness": fit, "stored_backend": row["backend"],
            "frames": int(len(frames)), "fps": fps, "mujoco_gl": os.environ.get("MUJOCO_GL"), "last_caption": texts[-1]}
    if out is not None:
        info["video"] = str(write_video(out, frames, fps))
    if png is not None:
        t = len(frames) - 1 if still_time is None else min(len(frames) - 1, int(round(still_time * fps)))
        Path(png).parent.mkdir(parents=True, exist_ok=True)
        write_png(Path(png), frames[t])
        info["png"] = str(png)
    return info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjxevo.render", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="run folder (holds run.sqlite)")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--best", action="store_true", help="the fittest individual ever evaluated in the run (default)")
    who.add_argument("--individual", type=int, help="an individual id (see report.md or the individuals table)")
    p.add_argument("--out", type=Path, help="video file: .mp4 (imageio-ffmpeg) or .gif")
    p.add_argument("--png", type=Path, help="still image (PNG) of the last frame, or of --still-time")
    p.add_argument("--still-time", type=float, help="time of the still in s (default: the end)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the run's evaluation duration)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    a = p.parse_args(argv)
    try:
        if a.out is None and a.png is None:
            raise UsageError("give --out VIDEO and/or --png STILL")
        if a.duration is not None and not 0 < a.duration <= 600:
            raise UsageError(f"--duration {a.duration}: allowed (0, 600] s")
        if a.still_time is not None and not 0 <= a.still_time <= 600:
            raise UsageError(f"--still-time {a.still_time}: allowed [0, 600] s")
        if not (16 <= a.width <= 4096 and 16 <= a.height <= 4096):
            raise UsageError("--width/--height: allowed 16..4096")
        for flag, path in (("--out", a.out), ("--png", a.png)):
            if path is not None:
                check_output_file(path, flag)
        info = render(a.run, a.out, a.png, a.individual, a.duration, a.width, a.height, a.still_time)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(info), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
