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


class _AtFrames:
    """A series sampled at the frames' times (``period`` [s] apart from 0): each frame
    takes the newest value at or before its time (the first value, before the series
    begins), so a video holds a few values a frame, whatever the bag's length."""

    def __init__(self, period: float):
        self.period, self.values, self.last = period, [], None

    def add(self, t: float, value) -> None:
        """A value at ``t`` [s] (times in order)."""
        while len(self.values) * self.period < t:  # the frames before t: the last value
            self.values.append(value if self.last is None else self.last)
        self.last = value

    def until(self, frames: int, default) -> list:
        """The values of the first ``frames`` frames."""
        last = self.last if self.last is not None else default
        return (self.values + [last] * frames)[:frames]


class Recording:
    """What a bag holds for a video, read once in log order: the joint positions [rad] and
    the kinetic energy and K_max [J] at each frame (``period`` [s] of bag time apart;
    times [s] from the bag's first message), and the energy over the whole run as a
    min/max envelope for the strip."""

    def __init__(self, bag, period: float = 1 / 30):
        import json

        from kecbf_ros.offline.envelope import Envelope
        from kecbf_ros.robots import robot

        reader = BagReader(bag)
        topics = reader.topics()
        self.notes: list[str] = []
        run = reader.metadata().get("kecbf_run", {})
        self.robot = robot(json.loads(run["robot"]) if "robot" in run else "panda")
        joints = self.robot.joint_names
        positions, energies = _AtFrames(period), _AtFrames(period)
        self.strip = Envelope(2)  # K, K_max [J] over the run
        start = end = None
        k_index, limit_index = STATUS_FIELDS.index("kinetic_energy"), \
            STATUS_FIELDS.index("k_max")
        truth_index = GROUND_TRUTH_FIELDS.index("kinetic_energy")
        for msg in reader.messages([t for t in (JOINT_STATES, STATUS, GROUND_TRUTH)
                                    if t in topics]):
            start = msg.log_time_ns if start is None else start
            end = msg.log_time_ns
            t = (msg.log_time_ns - start) * 1e-9
            m = msg.decode()
            if msg.topic == JOINT_STATES:
                positions.add(t, _in_order(m.name, m.position, joints))
            elif msg.topic == STATUS:
                for values in labelled_rows(m):
                    row = (values[k_index], values[limit_index])
                    energies.add(t, row)
                    self.strip.add_one(t, *row)
            elif STATUS not in topics:  # the sim's truth, when no filter ran
                for values in labelled_rows(m):
                    row = (values[truth_index], np.nan)
                    energies.add(t, row)
                    self.strip.add_one(t, *row)
        if start is None:
            if reader.message_count() == 0 or next(iter(reader.messages()), None) is None:
                raise KecbfError(f"{bag} holds no messages: nothing to render")
            start = end = 0
        self.duration_s = (end - start) * 1e-9
        self.frames = positions
        self.energies = energies
        self.has_positions = positions.last is not None
        if not self.has_positions:
            self.notes.append(f"no {JOINT_STATES} in {bag}: the arm is drawn at its home pose")
        self.has_energy = energies.last is not None
        if not self.has_energy:
            self.notes.append(f"no {STATUS} or {GROUND_TRUTH} in {bag}: no energy drawn")


def _in_order(names, values, joints) -> np.ndarray:
    """A joint state's positions in the order of the robot's ``joints`` (the sim's)."""
    index = {n: i for i, n in enumerate(names)}
    return np.array([values[index[n]] for n in joints]) if set(joints) <= set(index) \
        else np.asarray(values[:len(joints)], dtype=float)


def energy_strip(rec: Recording, t: float, now: tuple, width: int,
                 height: int) -> np.ndarray:
    """The strip under the arm: K (blue) and K_max (red) over the whole run, up to ``t``
    [s] drawn solid, a cursor at ``t``, and ``now`` (K, K_max [J] at ``t``) in text."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (width, height), PLOT_COLOURS["background"])
    draw = ImageDraw.Draw(image)
    if not rec.has_energy:
        draw.text((10, height // 2 - 6), "no energy recorded", fill=PLOT_COLOURS["text"])
        return np.asarray(image)
    top = float(np.nanmax([rec.strip.maximum(0), rec.strip.maximum(1), 1e-9])) * 1.1
    left, right, low, high = 8, width - 8, height - 8, 24
    span = max(rec.duration_s, 1e-9)

    def point(time_s, value):
        return (left + (right - left) * time_s / span, low - (low - high) * value / top)

    limit_t, limit = rec.strip.line(1)
    if len(limit) > 1:
        draw.line([point(a, b) for a, b in zip(limit_t, limit, strict=True)],
                  fill=PLOT_COLOURS["k_max"], width=2)
    energy_t, energy = rec.strip.line(0)
    shown = energy_t <= t
    trace = [point(a, b) for a, b in zip(energy_t[shown], energy[shown], strict=True)]
    if len(trace) > 1:
        draw.line(trace, fill=PLOT_COLOURS["k"], width=2)
    x = point(t, 0)[0]
    draw.line([(x, high), (x, low)], fill=PLOT_COLOURS["now"], width=1)
    energy_now, limit_now = now
    limit_text = f", K_max {limit_now:.3f} J" if np.isfinite(limit_now) else ""
    draw.text((left, 4), f"t {t:6.2f} s   K {energy_now:.3f} J{limit_text}",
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
    rec = Recording(bag, period=speed / fps)
    width, height = size[0] // 16 * 16, size[1] // 16 * 16  # whole H.264 macroblocks
    strip = 128
    frames = int(np.floor(rec.duration_s / speed * fps)) + 1
    poses = rec.frames.until(frames, None)
    energies = rec.energies.until(frames, (np.nan, np.nan))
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
            pose = poses[k] if poses[k] is not None else np.asarray(rec.robot.home)
            sim.reset(pose, np.zeros(sim.dof))
            arm = sim.render(width, height)
            sink.add(np.vstack([arm, energy_strip(rec, t, energies[k], width, strip)]))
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
