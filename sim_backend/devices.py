"""Simulated devices behind pbvic.interfaces, sharing the world's simulated clock.

* :class:`SimClock` — ``now_ns()`` is the simulation time (steps × timestep, exact integers).
* :class:`SimArm` — clocked (one state per 1 ms step); ``write`` feeds :class:`sim_backend.servo.JointServo`.
* :class:`SimForceTorque` — the F/T sensor at ``ft_site``; see its docstring for the sign.
* :class:`SimCamera` — rendered (grey uint8 images) or feature-level (``CameraFrame.points``), 26 Hz of
  simulated time, with scheduled occlusions and dropouts.

The lockstep runner steps the world (``world.step()``); devices only read it (the camera captures its
exposures in a step hook, exactly at ``k·period``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from pbvic.interfaces import Arm, Clock, ForceTorqueSensor, FrameGrabber, LifecycleState
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.types import (CameraFrame, JointCommand, JointState, Status, WrenchSample, frozen_array,
                         slot_constructor)
from sim_backend.camera import TrueCamera
from sim_backend.world import SURFACE_RGBA, CameraConfig, FTConfig, SimWorld

__all__ = ["SimClock", "SimArm", "SimForceTorque", "SimCamera", "make_devices", "in_intervals"]


_OK, _ERROR = Status.OK, Status.ERROR
_F64 = np.dtype(np.float64)
_ACTIVE = LifecycleState.ACTIVE  # a module global: an Enum member lookup per read costs more (1 kHz)
_joint_state = slot_constructor(JointState)  # one sample per 1 ms tick: no dataclass __init__
_wrench_sample = slot_constructor(WrenchSample)


def in_intervals(t_s: float, intervals) -> bool:
    for iv in intervals:
        if iv[0] <= t_s < iv[1]:
            return True
    return False


class SimClock(Clock):
    """Simulated time of a world [ns]."""

    def __init__(self, world: SimWorld):
        self.world = world

    def now_ns(self) -> int:
        return self.world.time_ns


class SimArm(Arm):
    """The simulated arm: a clocked arm whose controller cycle is the world step.

    ``read`` returns the state of the current step (``t_ns`` = simulation time, ``seq`` = step count,
    ``Status.OK``; ``Status.LOST`` when not active). ``write`` validates the set-point (type, shape 6,
    finite, inside the joint limits; ``dq`` empty or 6 finite values) and hands it to the servo; a rejected
    command is counted in ``counters.dropped_malformed`` (``counters.extra['rejected_inactive']`` when the
    device is not active) and leaves the previous set-point in force. Never raises.
    """

    clocked = True

    def __init__(self, world: SimWorld, clock: Clock | None = None, name: str = "sim_arm"):
        super().__init__(name, clock if clock is not None else SimClock(world))
        self.world = world
        self.period_s = float(world.m.opt.timestep)
        self.stale_after_s = 2.5 * self.period_s
        self._last: JointState | None = None
        self._lost = JointState(-1, -1, Status.LOST, frozen_array(np.full(6, np.nan)), frozen_array(np.full(6, np.nan)))
        self.counters.extra.update(rejected_inactive=0, accepted=0)
        self._lo_l = world.q_lower.tolist()
        self._hi_l = world.q_upper.tolist()
        # the arm's joints in MjData, as views bound once (MjData's buffers live as long as the world; an
        # attribute access of the bindings builds a new array object each time)
        self._qpos = world.d.qpos[world.qpos_slice]
        self._qvel = world.d.qvel[world.dof_slice]

    def on_activate(self) -> None:
        # hold the current position: no jump on activation
        self.world.servo.set_target(self.world.q())

    def read(self) -> JointState:
        if self.state is not _ACTIVE:
            self.counters.stale_reads += 1
            return self._lost
        w = self.world
        steps = w.steps
        last = self._last
        if last is not None and last.seq == steps:
            return last
        q = self._qpos.copy()
        q.setflags(False)  # positional: half the cost of write=False
        dq = self._qvel.copy()
        dq.setflags(False)
        st = _joint_state(steps * w.dt_ns, steps, _OK, q, dq)  # t_ns = world.time_ns
        self._last = st
        self.counters.received += 1
        return st

    def write(self, cmd: JointCommand) -> bool:
        try:
            if self.state is not _ACTIVE:
                self.counters.extra["rejected_inactive"] += 1
                return False
            q = cmd.q
            if type(q) is not np.ndarray or q.dtype is not _F64:  # (an equal dtype: asarray returns q itself)
                q = np.asarray(q, dtype=float)
            if q.shape != (6,):
                self.counters.dropped_malformed += 1
                return False
            # inside the limits (NaN fails every comparison, ±inf fails the limits)
            for x, lo, hi in zip(q.tolist(), self._lo_l, self._hi_l):
                if not (lo <= x <= hi):
                    self.counters.dropped_malformed += 1
                    return False
            dq = cmd.dq
            if dq is not None and len(dq) != 0:
                dq = np.asarray(dq, dtype=float)
                if dq.shape != (6,) or not all(math.isfinite(x) for x in dq.tolist()):
                    self.counters.dropped_malformed += 1
                    return False
            else:
                dq = None
            self.world.servo.set_target(q, dq)
            self.counters.extra["accepted"] += 1
            return True
        except Exception:  # noqa: BLE001 - a write never raises into the loop
            self.counters.dropped_malformed += 1
            return False


class SimForceTorque(ForceTorqueSensor):
    """Six-axis F/T sensor at ``ft_site`` (frame: origin at the flange, z along the stick away from it).

    **Sign.** The reading is the wrench that the tool side applies to the sensor — i.e. the wrench of the
    environment *and gravity* on everything beyond the sensor (plus that part's inertial forces), expressed
    in the sensor frame, torque about the sensor origin — the way a real sensor reads it:

    * at rest, out of contact: ``f_s = R_sᵀ (m_tool g)`` (the tool's weight, pointing down in the world),
      ``m_s = R_sᵀ (c × m_tool g)`` with ``c`` the tool's centre of mass relative to the sensor origin;
    * pressed statically: ``f_s(pressed) − f_s(rest) = R_sᵀ f_c``, with ``f_c`` the contact force of the
      environment on the robot in base (``SimWorld.true_contact_wrench()[0]``), so the tared,
      gravity-compensated reading rotated into base is ``h_e`` of MATH.md §0.3 (points up, out of the
      surface, while pressing).

    MuJoCo's force/torque sensor pair reports the opposite (the force the parent applies to the tool
    subtree); this class negates it. Then ``+ bias + N(0, σ²)`` per axis, clipped to ``±force_range`` /
    ``±torque_range``: a sample with a clipped axis has ``Status.ERROR`` and ``saturated`` (6 bools) set.
    During a scheduled dropout no new sample arrives: ``read`` returns the last sample, ``STALE`` (``LOST``
    after ``lost_after_s`` or if there is none). During a scheduled packet loss each new sample is lost
    with its probability (drawn from a generator of its own, which leaves the noise generator's sequence
    alone): ``read`` returns the last sample that arrived, as a network sensor's driver does, ``STALE``
    once it is older than ``stale_after_s``.
    """

    def __init__(self, world: SimWorld, cfg: FTConfig | None = None, clock: Clock | None = None, name: str = "sim_ft"):
        super().__init__(name, clock if clock is not None else SimClock(world))
        self.world = world
        self.cfg = cfg = cfg if cfg is not None else FTConfig()
        self.rate_hz = 1.0 / float(world.m.opt.timestep)
        self.stale_after_s = 2.5 / self.rate_hz
        self.lost_after_s = 0.05
        self._fa, self._ta = world.ft_force_adr, world.ft_torque_adr
        self._sf = np.broadcast_to(np.asarray(cfg.noise_force_std, dtype=float), (3,)).copy()
        self._st = np.broadcast_to(np.asarray(cfg.noise_torque_std, dtype=float), (3,)).copy()
        self._bias = np.concatenate([np.asarray(cfg.bias_force, float), np.asarray(cfg.bias_torque, float)])
        self._rng = np.random.default_rng(cfg.seed)
        self._range = np.array([cfg.force_range] * 3 + [cfg.torque_range] * 3, dtype=float)
        self._dropouts = tuple(cfg.dropouts)
        self._losses = tuple(cfg.packet_loss)
        self._loss_rng = np.random.default_rng(cfg.seed + 1_000_003)
        if self._ta != self._fa + 3:
            raise ValueError("F/T sensor pair: torque data must follow the force data")
        self._raw = world.d.sensordata[self._fa:self._fa + 6]  # a view bound once (see SimArm)
        self._sig = np.concatenate([self._sf, self._st])
        self._noisy = bool(np.any(self._sig > 0))
        self._range_l = self._range.tolist()
        self._tare = np.zeros(6)
        self._offset = self._bias.copy()
        self._offset_l = self._offset.tolist()  # what read() uses: kept with _offset
        self._last: WrenchSample | None = None
        self._last_seq_step = -1
        self._loss_step = -1  # the step whose loss draw _loss_now holds
        self._loss_now = False
        self.saturated = np.zeros(6, dtype=bool)
        self._lost = WrenchSample(-1, -1, Status.LOST, frozen_array(np.full(3, np.nan)), frozen_array(np.full(3, np.nan)))
        self._seq = 0
        self._any_saturated = False  # saturated[] holds a True somewhere (cleared only then)
        # Noise is drawn in blocks: the Generator fills element by element, so a (k, 6) block holds exactly
        # the values k calls of standard_normal(6) would give (same sequence per seed), for one call per k.
        self._noise = np.empty((self._NOISE_BLOCK, 6))
        self._noise_i = self._NOISE_BLOCK
        self._noise_l: list = []  # the block as lists of floats
        self.counters.extra.update(saturated=0, dropout_reads=0, packets_lost=0)

    _NOISE_BLOCK = 1000

    def true_wrench_s(self) -> np.ndarray:
        """Noise-free, bias-free reading (6,) at the current step (sign as in the class docstring)."""
        sd = self.world.d.sensordata
        out = np.empty(6)
        out[:3] = sd[self._fa:self._fa + 3]
        out[3:] = sd[self._ta:self._ta + 3]
        np.negative(out, out=out)
        return out

    def bias(self) -> bool:
        """Software tare: subtract the current noise-free reading from now on (like a sensor's bias command)."""
        self._tare[:] = self.true_wrench_s()
        self._offset = self._bias - self._tare
        self._offset_l = self._offset.tolist()
        return True

    def read(self) -> WrenchSample:
        if self.state is not _ACTIVE:
            self.counters.stale_reads += 1
            return self._lost
        w = self.world
        steps = w.steps
        now = steps * w.dt_ns  # = w.time_ns
        if self._dropouts and in_intervals(now * 1e-9, self._dropouts):
            self.counters.extra["dropout_reads"] += 1
            self.counters.stale_reads += 1
            last = self._last
            if last is None or now - last.t_ns > int(self.lost_after_s * 1e9):
                return self._lost
            if last.status is not Status.STALE:
                last = WrenchSample(last.t_ns, last.seq, Status.STALE, last.force, last.torque)
                self._last = last
            return last
        if self._last_seq_step == steps and self._last is not None:
            return self._last
        if self._losses and self._lost_now(now):
            return self._last_or_stale(now)
        # x = −raw + bias − tare (+ noise) in Python floats: the same IEEE operations, in the same order, as
        # the numpy expression (offset − raw) + noise, without two ufunc calls on 6-vectors
        o0, o1, o2, o3, o4, o5 = self._offset_l
        b0, b1, b2, b3, b4, b5 = self._raw.tolist()
        if self._noisy:
            i = self._noise_i
            if i == self._NOISE_BLOCK:
                nb = self._noise
                self._rng.standard_normal(out=nb)
                nb *= self._sig  # row-wise, the same products as standard_normal(6) * sig
                self._noise_l = nb.tolist()
                i = 0
            n0, n1, n2, n3, n4, n5 = self._noise_l[i]
            self._noise_i = i + 1
            a0, a1, a2, a3, a4, a5 = (o0 - b0 + n0, o1 - b1 + n1, o2 - b2 + n2, o3 - b3 + n3, o4 - b4 + n4,
                                      o5 - b5 + n5)
        else:
            a0, a1, a2, a3, a4, a5 = o0 - b0, o1 - b1, o2 - b2, o3 - b3, o4 - b4, o5 - b5
        x = np.array((a0, a1, a2, a3, a4, a5))
        status = _OK
        r0, r1, r2, r3, r4, r5 = self._range_l
        # NaN compares false, as in the per-axis test
        if (a0 > r0 or a0 < -r0 or a1 > r1 or a1 < -r1 or a2 > r2 or a2 < -r2
                or a3 > r3 or a3 < -r3 or a4 > r4 or a4 < -r4 or a5 > r5 or a5 < -r5):
            np.greater(np.abs(x), self._range, out=self.saturated)
            np.clip(x, -self._range, self._range, out=x)
            status = _ERROR
            self.counters.extra["saturated"] += 1
            self._any_saturated = True
        elif self._any_saturated:
            self.saturated[:] = False
            self._any_saturated = False
        x.setflags(False)
        self._seq += 1
        s = _wrench_sample(now, self._seq, status, x[:3], x[3:])
        self._last = s
        self._last_seq_step = steps
        self.counters.received += 1
        return s


    def _lost_now(self, now: int) -> bool:
        """This step's sample is lost (drawn once per step)."""
        w = self.world
        if self._loss_step == w.steps:
            return self._loss_now
        self._loss_step = w.steps
        t = now * 1e-9
        p = next((iv[2] for iv in self._losses if iv[0] <= t < iv[1]), 0.0)
        self._loss_now = p > 0.0 and self._loss_rng.random() < p
        if self._loss_now:
            self.counters.extra["packets_lost"] += 1
            self.counters.lost += 1
        return self._loss_now

    def _last_or_stale(self, now: int) -> WrenchSample:
        last = self._last
        if last is None or now - last.t_ns > int(self.lost_after_s * 1e9):
            return self._lost
        if last.status is Status.OK and now - last.t_ns > int(self.stale_after_s * 1e9):
            last = WrenchSample(last.t_ns, last.seq, Status.STALE, last.force, last.torque)
            self._last = last
        return last


class SimCamera(FrameGrabber):
    """The fixed camera: exposures at ``phase + k·period`` of simulated time (26 Hz), captured in a world step hook.

    ``mode="rendered"``: offscreen MuJoCo rendering at W×H, grey uint8, top row first (``image``).
    ``mode="features"``: the TRUE landmark centres projected by the true camera plus N(0, σ²) pixel noise
    per coordinate (``points`` N×2, OpenCV pixel-index convention), NaN for a landmark outside the image,
    behind the camera, hidden by the arm (ray cast, ``ray_occlusion``) or by a scheduled occlusion.
    Faults: ``occlusions`` ((t0, t1, indices), ...) hide landmarks (rendered mode: the disks take the
    surface colour); ``dropouts`` ((t0, t1), ...) skip exposures: ``read`` then returns the last frame as
    ``STALE`` (``LOST`` if there is none). ``last_true_points`` holds the noise-free projection (N×2) of the
    latest frame for ground-truth logging. ``index``: which of the world's cameras (0: its first, ``true_cam``).
    """

    def __init__(self, world: SimWorld, cfg: CameraConfig | None = None, clock: Clock | None = None,
                 name: str = "sim_camera", index: int = 0):
        super().__init__(name, clock if clock is not None else SimClock(world))
        self.world = world
        self.cfg = cfg = cfg if cfg is not None else CameraConfig()
        if cfg.mode not in ("rendered", "features"):
            raise ValueError(f"camera mode: expected 'rendered' or 'features', got {cfg.mode!r}")
        if not (isinstance(index, int) and 0 <= index < world.n_cameras):
            raise ValueError(f"camera index: expected 0 … {world.n_cameras - 1} (the world's cameras), got {index!r}")
        self.index = index
        self.camera_id = world.camera_ids[index]
        placement = world.cfg.placement(index)
        self.width = int(placement.width)
        self.height = int(placement.height)
        self.period_ns = int(round(cfg.period_s * 1e9))
        self.phase_ns = int(round(cfg.phase_s * 1e9))
        if not 0 <= self.phase_ns < self.period_ns:
            raise ValueError(f"camera phase_s: expected 0 ≤ phase < period_s, got {cfg.phase_s}")
        self.rate_hz = 1.0 / cfg.period_s
        self.stale_after_s = 1.5 * cfg.period_s
        self.camera: TrueCamera = world.true_camera(index)
        self._rng = np.random.default_rng(cfg.seed)
        self._renderer = None
        self._rgb = None
        self._last: CameraFrame | None = None
        self._pending: list = []  # (deliver_ns, frame) of exposures not yet readable (latency)
        self._latency_ns = int(round(cfg.latency_s * 1e9))
        if self._latency_ns < 0:
            raise ValueError(f"camera latency_s: expected >= 0, got {cfg.latency_s}")
        self._missed = False
        self._seq = 0
        self._next_ns = 0
        self.last_true_points = None
        self.counters.extra.update(frames=0, dropped_exposures=0, render_s=0.0)
        self._lm_o = np.asarray(PAPER_LANDMARKS_O, dtype=float)
        self._cam_pos = np.array(self.camera.p_base_cam)
        world.add_step_hook(self._on_step)

    # --- lifecycle -----------------------------------------------------------------------------------
    def on_configure(self) -> None:
        if self.cfg.mode == "rendered" and self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.world.m, self.height, self.width)
            except Exception as exc:  # noqa: BLE001 - configure may raise; say what to do
                raise RuntimeError(
                    f"cannot create the offscreen renderer ({exc}); set MUJOCO_GL=egl (or osmesa) before "
                    "MuJoCo is first imported, or use the feature-level camera (mode='features')"
                ) from exc
            self._rgb = np.zeros((self.height, self.width, 3), dtype=np.uint8)

    def on_activate(self) -> None:
        now = self.world.time_ns
        k = -(-(now - self.phase_ns) // self.period_ns)  # ceil
        self._next_ns = self.phase_ns + k * self.period_ns
        if now == self._next_ns:
            self._capture(now)

    def on_close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.close()
            except Exception:  # noqa: BLE001
                pass
            self._renderer = None

    # --- capture -------------------------------------------------------------------------------------
    def _on_step(self, world: SimWorld) -> None:
        now = world.steps * world.dt_ns
        if self._pending and self._pending[0][0] <= now:
            self._deliver(now)
        if now >= self._next_ns and self.state is _ACTIVE:
            self._capture(now)

    def _deliver(self, now: int) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, frame = self._pending.pop(0)
            if frame is None:
                self._missed = True
            else:
                self._last = frame
                self._missed = False
                self.notify_frame()

    def hidden_landmarks(self, t_s: float) -> set:
        hidden = set()
        for t0, t1, idx in self.cfg.occlusions:
            if t0 <= t_s < t1:
                hidden.update(int(i) for i in idx)
        return hidden

    def true_landmarks_base(self) -> np.ndarray:
        """Landmark centres in base at the current simulation state (N×3)."""
        w = self.world
        p = w.d.mocap_pos[w._mocap]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, w.d.mocap_quat[w._mocap])
        return p + self._lm_o @ R.reshape(3, 3).T

    def _capture(self, now: int) -> None:
        self._next_ns += self.period_ns
        while self._next_ns <= now:
            self._next_ns += self.period_ns
        t_s = now * 1e-9
        if self.cfg.dropouts and in_intervals(t_s, self.cfg.dropouts):
            self.counters.extra["dropped_exposures"] += 1
            self.counters.lost += 1
            if self._latency_ns > 0:
                self._pending.append((now + self._latency_ns, None))  # noticed when it would have arrived
            else:
                self._missed = True
            return
        hidden = self.hidden_landmarks(t_s) if self.cfg.occlusions else set()
        P = self.true_landmarks_base()
        uv_true = self.camera.project_true(P)
        self.last_true_points = uv_true
        self._seq += 1
        if self.cfg.mode == "rendered":
            img = self._render(hidden)
            frame = CameraFrame(now, self._seq, Status.OK, image=img, points=None)
        else:
            frame = CameraFrame(now, self._seq, Status.OK, image=None, points=self.feature_points(hidden, P, uv_true))
        if self._latency_ns > 0:
            self._pending.append((now + self._latency_ns, frame))
        else:
            self._last = frame
            self._missed = False
            self.notify_frame()  # wait_for of a thread other than the one stepping the world
        self.counters.extra["frames"] += 1
        self.counters.received += 1

    def feature_points(self, hidden: set, P: np.ndarray | None = None, uv_true: np.ndarray | None = None) -> np.ndarray:
        """The feature-level camera's points at the current state: the true projections plus pixel noise,
        NaN rows for landmarks hidden, outside the image or (``ray_occlusion``) behind the arm."""
        if P is None:
            P = self.true_landmarks_base()
        if uv_true is None:
            uv_true = self.camera.project_true(P)
        uv = uv_true.copy()
        if self.cfg.pixel_noise_px > 0:
            uv += self.cfg.pixel_noise_px * self._rng.standard_normal(uv.shape)
        bad = ~self.camera.in_image(uv_true)
        for i in hidden:
            bad[i] = True
        if self.cfg.ray_occlusion:
            bad |= self.world.occluded(self._cam_pos, P)
        uv[bad] = np.nan
        uv.setflags(write=False)
        return uv

    def _render(self, hidden: set) -> np.ndarray:
        import time

        w = self.world
        t0 = time.perf_counter()
        saved = None
        if hidden:
            ids = [w.landmark_geoms[i] for i in hidden if 0 <= i < len(w.landmark_geoms)]
            saved = (ids, w.m.geom_rgba[ids].copy())
            w.m.geom_rgba[ids] = SURFACE_RGBA
        r = self._renderer
        r.update_scene(w.d, camera=self.camera_id)
        r.render(out=self._rgb)
        if saved is not None:
            w.m.geom_rgba[saved[0]] = saved[1]
        rgb = self._rgb
        # ITU-R BT.601 luma, integer arithmetic
        g = (rgb[..., 0].astype(np.uint16) * 77 + rgb[..., 1].astype(np.uint16) * 150
             + rgb[..., 2].astype(np.uint16) * 29) >> 8
        img = g.astype(np.uint8)
        img.setflags(write=False)
        self.counters.extra["render_s"] += time.perf_counter() - t0
        return img

    def render_now(self) -> np.ndarray:
        """Render the current state (grey uint8), outside the frame schedule (tests, tools)."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.world.m, self.height, self.width)
            self._rgb = np.zeros((self.height, self.width, 3), dtype=np.uint8)
        return self._render(set())

    # --- read ----------------------------------------------------------------------------------------
    def read(self) -> CameraFrame:
        if self.state is not _ACTIVE or self._last is None:
            self.counters.stale_reads += 1
            return CameraFrame(-1, -1, Status.LOST)
        f = self._last
        if self._missed:
            self.counters.stale_reads += 1
            return CameraFrame(f.t_ns, f.seq, Status.STALE, f.image, f.points)
        t = f.t_ns
        # age_status's OK case inline (active, stamped, fresh): the lockstep loop reads the camera every tick
        if t >= 0 and self.clock.now_ns() - t <= int(self.stale_after_s * 1e9):
            return f
        st = self.age_status(t)
        if st is not Status.OK:
            self.counters.stale_reads += 1
            return CameraFrame(f.t_ns, f.seq, st, f.image, f.points)
        return f


def make_devices(world: SimWorld, clock: SimClock | None = None):
    """``(clock, arm, ft, camera)`` of ``world``, sharing its simulated clock (or ``clock``)."""
    clock = clock if clock is not None else SimClock(world)
    return clock, SimArm(world, clock), SimForceTorque(world, world.cfg.ft, clock), SimCamera(world, world.cfg.cam, clock)
