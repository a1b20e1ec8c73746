"""``kecbf render``: a video of a recorded run. The arm drawn by MuJoCo offscreen
(MUJOCO_GL=egl) at the recorded joint states, the kinetic energy against K_max drawn
beneath it, at the bag's speed. MP4 (H.264) through imageio-ffmpeg's own ffmpeg; GIF
through Pillow."""

import sys
from pathlib import Path

import numpy as np

from kecbf_ros.bags.bagfile import BagReader
from kecbf_ros.contract import (
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    JOINT_STATES,
    STATUS,
    STATUS_FIELDS,
    labelled_rows,
)
from kecbf_ros.errors import KecbfError

FORMATS = (".mp4", ".gif")
PLOT_COLOURS = {"background": (250, 250, 250), "k": (31, 119, 180), "k_max": (214, 39, 40),
                "now": (120, 120, 120), "text": (20, 20, 20)}


class Recording:
    """What a bag holds for a video: joint positions [rad] at their stamps, and the
    kinetic energy and K_max [J] at theirs (times [s] from the bag's start)."""

    def __init__(self, bag):
        import json

        from kecbf_ros.robots import robot

        reader = BagReader(bag)
        topics = reader.topics()
        self.notes: list[str] = []
        run = reader.metadata().get("kecbf_run", {})
        self.robot = robot(json.loads(run["robot"]) if "robot" in run else "panda")
        joints = self.robot.joint_names
        stamps, positions, names = [], [], None
        energy_t, energy, limit = [], [], []
        start = None
        for msg in reader.messages([t for t in (JOINT_STATES, STATUS, GROUND_TRUTH)
                                    if t in topics]):
            start = msg.log_time_ns if start is None else min(start, msg.log_time_ns)
            m = msg.decode()
            if msg.topic == JOINT_STATES:
                names = names or list(m.name)
                stamps.append(msg.log_time_ns)
                positions.append(_in_order(m.name, m.position, joints))
            elif msg.topic == STATUS:
                for values in labelled_rows(m):
                    row = dict(zip(STATUS_FIELDS, values, strict=False))
                    energy_t.append(msg.log_time_ns)
                    energy.append(row["kinetic_energy"])
                    limit.append(row["k_max"])
            elif STATUS not in topics:  # the sim's truth, when no filter ran
                for values in labelled_rows(m):
                    row = dict(zip(GROUND_TRUTH_FIELDS, values, strict=False))
                    energy_t.append(msg.log_time_ns)
                    energy.append(row["kinetic_energy"])
                    limit.append(np.nan)
        if start is None:
            start = min((m.log_time_ns for m in reader.messages()), default=None)
            if start is None:
                raise KecbfError(f"{bag} holds no messages: nothing to render")
        end = max([start, *stamps, *energy_t])
        self.duration_s = (end - start) * 1e-9
        self.t = (np.array(stamps, dtype=np.int64) - start) * 1e-9
        self.q = np.array(positions) if positions else np.array([self.robot.home])
        if not positions:
            self.t = np.zeros(1)
            self.notes.append(f"no {JOINT_STATES} in {bag}: the arm is drawn at its home pose")
        self.energy_t = (np.array(energy_t, dtype=np.int64) - start) * 1e-9
        self.energy, self.k_max = np.array(energy), np.array(limit)
        if not energy:
            self.notes.append(f"no {STATUS} or {GROUND_TRUTH} in {bag}: no energy drawn")

    def q_at(self, t: float) -> np.ndarray:
        """The newest recorded position at ``t`` [s] (the first before it begins)."""
        return self.q[max(int(np.searchsorted(self.t, t, side="right")) - 1, 0)]


def _in_order(names, values, joints) -> np.ndarray:
    """A joint state's positions in the order of the robot's ``joints`` (the sim's)."""
    index = {n: i for i, n in enumerate(names)}
    return np.array([values[index[n]] for n in joints]) if set(joints) <= set(index) \
        else np.asarray(values[:len(joints)], dtype=float)


def energy_strip(rec: Recording, t: float, width: int, height: int) -> np.ndarray:
    """The strip under the arm: K (blue) and K_max (red) over the whole run, up to ``t``
    drawn solid, a cursor at ``t``, and the values at ``t`` in text."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (width, height), PLOT_COLOURS["background"])
    draw = ImageDraw.Draw(image)
    if not len(rec.energy):
        draw.text((10, height // 2 - 6), "no energy recorded", fill=PLOT_COLOURS["text"])
        return np.asarray(image)
    top = float(np.nanmax([*rec.energy, *rec.k_max, 1e-9])) * 1.1
    left, right, low, high = 8, width - 8, height - 8, 24
    span = max(rec.duration_s, 1e-9)

    def point(time_s, value):
        return (left + (right - left) * time_s / span, low - (low - high) * value / top)

    if np.isfinite(rec.k_max).any():
        draw.line([point(a, b) for a, b in zip(rec.energy_t, rec.k_max, strict=True)
                   if np.isfinite(b)], fill=PLOT_COLOURS["k_max"], width=2)
    shown = rec.energy_t <= t
    trace = [point(a, b) for a, b in zip(rec.energy_t[shown], rec.energy[shown], strict=True)]
    if len(trace) > 1:
        draw.line(trace, fill=PLOT_COLOURS["k"], width=2)
    x = point(t, 0)[0]
    draw.line([(x, high), (x, low)], fill=PLOT_COLOURS["now"], width=1)
    i = max(int(np.searchsorted(rec.energy_t, t, side="right")) - 1, 0)
    limit = f", K_max {rec.k_max[i]:.3f} J" if np.isfinite(rec.k_max[i]) else ""
    draw.text((left, 4), f"t {t:6.2f} s   K {rec.energy[i]:.3f} J{limit}",
              fill=PLOT_COLOURS["text"])
    return np.asarray(image)


def _progress(done: int, total: int) -> None:
    filled = round(30 * done / total)
    sys.stderr.write(f"\rkecbf render: [{'#' * filled}{'.' * (30 - filled)}] "
                     f"{done}/{total} frames")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def render(bag, output, fps: float = 30.0, size: tuple[int, int] = (640, 480),
           speed: float = 1.0, progress: bool = True) -> dict:
    """Render ``bag`` into ``output`` (.mp4 or .gif); a summary with the frame count."""
    output = Path(output)
    if output.suffix.lower() not in FORMATS:
        raise KecbfError(f"-o {output}: a video file ending in {' or '.join(FORMATS)}")
    if not (fps > 0 and speed > 0 and size[0] >= 64 and size[1] >= 64):
        raise KecbfError(f"fps {fps}, speed {speed}, size {size}: fps and speed > 0, "
                         "at least 64x64 pixels")
    rec = Recording(bag)
    width, height = size[0] // 16 * 16, size[1] // 16 * 16  # whole H.264 macroblocks
    strip = 128
    frames = int(np.floor(rec.duration_s / speed * fps)) + 1
    from sim_bridge.panda_sim import PandaSim, SimConfig

    arm = rec.robot
    sim = PandaSim(SimConfig() if arm.name == "panda" else SimConfig(
        plant="ideal", urdf_path=str(arm.urdf), joint_names=arm.joint_names,
        ee_frame=arm.ee_frame, home=arm.home, torque_limits=arm.torque_limits,
        armature=0.0, joint_damping=0.0, joint_friction=0.0))
    sim.model.vis.global_.offwidth = max(width, sim.model.vis.global_.offwidth)
    sim.model.vis.global_.offheight = max(height, sim.model.vis.global_.offheight)
    output.parent.mkdir(parents=True, exist_ok=True)
    sink = _Mp4(output, (width, height + strip), fps) if output.suffix.lower() == ".mp4" \
        else _Gif(output, fps)
    try:
        for k in range(frames):
            t = k * speed / fps
            sim.reset(rec.q_at(t), np.zeros(sim.dof))
            arm = sim.render(width, height)
            sink.add(np.vstack([arm, energy_strip(rec, t, width, strip)]))
            if progress and (k % 10 == 9 or k == frames - 1):
                _progress(k + 1, frames)
    finally:
        sink.close()
        sim.close()
    return {"output": str(output), "frames": frames, "fps": fps,
            "duration_s": frames / fps, "notes": rec.notes}


class _Mp4:
    def __init__(self, path: Path, size: tuple[int, int], fps: float):
        import imageio_ffmpeg

        self._writer = imageio_ffmpeg.write_frames(str(path), size, fps=fps, codec="libx264",
                                                   pix_fmt_out="yuv420p", quality=7,
                                                   macro_block_size=16)
        self._writer.send(None)  # start ffmpeg

    def add(self, frame: np.ndarray) -> None:
        self._writer.send(np.ascontiguousarray(frame))

    def close(self) -> None:
        self._writer.close()


class _Gif:
    """GIF frames last whole hundredths of a second: the nearest to 1/fps."""

    def __init__(self, path: Path, fps: float):
        self.path, self.frames = path, []
        self.duration_ms = max(10, round(100.0 / fps) * 10)

    def add(self, frame: np.ndarray) -> None:
        from PIL import Image

        self.frames.append(Image.fromarray(frame).quantize(colors=128))

    def close(self) -> None:
        if self.frames:
            self.frames[0].save(self.path, save_all=True, append_images=self.frames[1:],
                                duration=self.duration_ms, loop=0)
