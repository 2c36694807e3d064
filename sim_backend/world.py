"""The MuJoCo world of the lockstep simulation: the arm, the object with its landmarks, the camera.

Composition (the arm file ``pbvic/models/arm6.xml`` is loaded unchanged with ``MjSpec.from_file`` and the
world is added around it):

* the arm at the origin, six ``position`` actuators driven by :class:`sim_backend.servo.JointServo`
  (gravity compensation through the actuators, torque limits on the joints);
* the object: a mocap body (moved kinematically by :meth:`SimWorld.step` for the configured motion) whose
  frame is the object frame of ``pbvic.objects`` (origin on the surface, ``z_o`` the outward normal):
  ``plane``: a thin light box whose top face is ``z_o = 0``; ``sphere``: the same plate plus a dome, a
  sphere geom of radius ``ρ`` centred at ``dome_center_o(ρ)``;
* the 8 landmark disks: flat (0.2 mm) dark cylinders lying 0.1 mm above the plate, visual only
  (``contype = conaffinity = 0``);
* contact: only ``tip_sphere`` against the object geoms, through explicit contact pairs (the tool sphere's
  own contype/conaffinity are cleared so nothing else collides). ``condim = 1``: the paper's frictionless
  point contact, one constraint row per contact, and no tangential force that would bias the force-normal
  measurement of the estimator;
* contact stiffness ``k`` by the measured recipe (DESIGN.md): ``solimp = 0.95 0.95 0.001 0.5 2`` (constant
  impedance d = 0.95) and a direct ``solref = -s -b`` with ``s = k(1−d)·A``, ``b = 2√(s·d)/d``, where
  ``A`` is the contact row's ``efc_diagA``; for a contact between the tool body and the (static, mocap)
  object MuJoCo uses ``A = body_invweight0[tool, 0]``, pose independent (checked by a press in the tests);
  for this arm A = 0.12482, ``solref = -287.086 -34.768``: F/depth = 46 000 N/m within 0.01 % (flat, tilted,
  dome, 1–4 mm). The recipe's damping is a physical contact damper ``B = b·d/((1−d)·A)`` ≈ 5.3 kN·s/m
  (``SimWorld.contact_damping``; f = k·depth + B·d(depth)/dt in slow motion), ≈ 4.4× critical for the arm's
  reflected mass — a dissipation the impedance controller sees; ``contact_damping_nspm`` overrides it.
  In fast transients the soft constraint is *not* that spring-damper: with d = 0.95 the penetration follows
  MuJoCo's reference dynamics ``r̈ = −b ṙ − s r`` (≈ 2.7 Hz here) and the force is mostly what holds the
  arm's push, as on a nearly rigid contact that yields slowly. Measured at a 10 mm/s touch-down: 9.4 N at
  0.58 mm depth (k·depth = 27 N), 5.2 N at 4 µm while the tip recedes. A smaller d with the same recipe is
  more spring-like and keeps the static k, but hits harder: at the paper's touch-down d = 0.2 peaks at
  41 N and d = 0.5 at 16 N, against 13 N here (d = 0.5 also did not bounce); the DESIGN.md recipe stays;
* a fixed camera (``true_cam``) looking at the object from the side of the arm, one directional light plus
  a dim headlight, no shadows, multisampling off (``CameraPlacement.multisamples``);
* around it MuJoCo's black void, or a :class:`Backdrop` (flat sky colour, plain or checkered floor) that
  detection tests use to vary what surrounds the plate; :meth:`SimWorld.set_object_pose` moves the object
  without rebuilding the world;
* for calibration, a :class:`CalibrationTarget`: a printed board (any grey image, e.g. a checkerboard) on a
  thin visual-only box, free in the world (moved by :meth:`SimWorld.set_target_pose`) or fixed on the tool;
  ``tool_mass_kg`` / ``tool_com_m`` give the tool another load than the shipped stick's.

Ground truth accessors: :meth:`object_pose`, :meth:`true_contact_wrench`, :meth:`contact_depth`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.optimize import least_squares

from pbvic.objects import (
    DEFAULT_SPHERE_RADIUS_M,
    LANDMARK_DIAMETER_M,
    PAPER_LANDMARKS_O,
    dome_center_o,
)
from pbvic.spatial import quat_exp, quat_mul, quat_to_rot, rot_to_quat, rpy_to_rot
from sim_backend.servo import JointServo, ServoConfig

_RENDERED_GROUPS = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # what MuJoCo's renderer draws by default

__all__ = [
    "CameraPlacement",
    "Backdrop",
    "CalibrationTarget",
    "FTConfig",
    "CameraConfig",
    "WorldConfig",
    "SimWorld",
    "ARM_JOINTS",
]

ARM_JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
#: the IK's default seed: the arm above the table in front of the base, the wrist bent down
IK_SEED = (0.0, 0.3, -0.3, 0.0, 1.5, 0.0)

#: solimp giving a constant impedance d = 0.95 (DESIGN.md recipe)
CONTACT_SOLIMP = (0.95, 0.95, 0.001, 0.5, 2.0)
SURFACE_RGBA = (0.85, 0.85, 0.82, 1.0)
LANDMARK_RGBA = (0.04, 0.04, 0.04, 1.0)


def _look_at(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera rotation (columns x right, y up, z backwards) looking from ``pos`` at ``target``."""
    f = target - pos
    f = f / np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight down: pick world x as image right
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    z = -f
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


@dataclass
class CameraPlacement:
    """Fixed camera looking at ``target_m`` (None: the object's initial position) from ``distance_m``,
    ``elevation`` above the horizontal and ``azimuth`` about the vertical (−π/2: from −y, beside the arm)."""

    target_m: tuple | None = None
    distance_m: float = 1.2
    elevation: float = math.radians(40.0)
    azimuth: float = -math.pi / 2.0
    fovy: float = math.radians(45.0)
    width: int = 640
    height: int = 480
    #: offscreen multisamples per pixel: 0 renders hard pixel edges (fast, the default); 4 averages the
    #: pixel's area like a sensor, which a dot seen 70° off its normal, 3 px high, needs for 0.1 px centroids
    multisamples: int = 0


@dataclass
class FTConfig:
    """Simulated six-axis F/T sensor (see devices.SimForceTorque)."""

    noise_force_std: float | tuple = 0.0  # N, per axis (scalar or 3)
    noise_torque_std: float | tuple = 0.0  # N·m, per axis
    bias_force: tuple = (0.0, 0.0, 0.0)  # N
    bias_torque: tuple = (0.0, 0.0, 0.0)  # N·m
    force_range: float = 130.0  # N, per axis
    torque_range: float = 10.0  # N·m, per axis
    dropouts: tuple = ()  # ((t0_s, t1_s), ...): no new sample in [t0, t1)
    packet_loss: tuple = ()  # ((t0_s, t1_s, p), ...): each new sample in [t0, t1) lost with probability p
    seed: int = 1


@dataclass
class CameraConfig:
    """Simulated camera (see devices.SimCamera)."""

    mode: str = "rendered"  # "rendered" | "features"
    period_s: float = 0.038  # 26 Hz of simulated time
    phase_s: float = 0.0  # exposures at phase_s + k·period_s
    pixel_noise_px: float = 0.0  # feature mode: Gaussian σ per coordinate
    occlusions: tuple = ()  # ((t0_s, t1_s, (landmark indices...)), ...)
    dropouts: tuple = ()  # ((t0_s, t1_s), ...): no new frame in [t0, t1)
    ray_occlusion: bool = True  # feature mode: NaN for landmarks hidden behind the arm (ray cast)
    latency_s: float = 0.0  # a frame becomes readable this long after its exposure (t_ns stays the exposure)
    seed: int = 2


@dataclass
class Backdrop:
    """What the camera sees around the object (to test detection against other surroundings than the
    default black void): ``sky_rgb`` fills everything behind the scene (a flat skybox; black is MuJoCo's
    own clear colour), ``floor_rgb`` adds a visual-only floor plane at ``floor_height_m`` (None: no floor),
    ``checker_rgb`` makes it a checkerboard of ``checker_size_m`` squares in the two colours."""

    sky_rgb: tuple = (0.0, 0.0, 0.0)
    floor_rgb: tuple | None = None
    checker_rgb: tuple | None = None
    floor_height_m: float = 0.0
    checker_size_m: float = 0.05

    def validate(self) -> None:
        for key in ("sky_rgb", "floor_rgb", "checker_rgb"):
            v = getattr(self, key)
            if v is None and key != "sky_rgb":
                continue
            a = np.asarray(v, dtype=float)
            if a.shape != (3,) or not np.all((a >= 0.0) & (a <= 1.0)):
                raise ValueError(f"backdrop {key}: expected 3 numbers in [0, 1], got {v!r}")
        if self.checker_rgb is not None and self.floor_rgb is None:
            raise ValueError("backdrop checker_rgb: needs floor_rgb (the checker's other colour)")
        if not math.isfinite(self.floor_height_m):
            raise ValueError(f"backdrop floor_height_m: expected a finite number, got {self.floor_height_m!r}")
        if not (math.isfinite(self.checker_size_m) and self.checker_size_m > 0):
            raise ValueError(f"backdrop checker_size_m: expected > 0 m, got {self.checker_size_m!r}")


@dataclass
class CalibrationTarget:
    """A flat printed target: ``image`` (grey uint8, H×W, top row first) printed at ``pixel_size_m`` per pixel
    on a 1 mm box, visual only. Its frame (the image frame) has its origin at the image's top-left corner,
    x along the image rows (to the right), y down the image, z into the target (the printed face looks along
    −z). ``mount = "world"``: a free (mocap) target whose frame is at ``position_m``/``rpy`` in the base,
    moved by :meth:`SimWorld.set_target_pose`; ``mount = "tool"``: fixed on the tool body, ``position_m``/``rpy``
    in the tool (= F/T sensor) frame, without mass (the tool's inertia is given explicitly)."""

    image: np.ndarray
    pixel_size_m: float
    mount: str = "world"
    position_m: tuple = (0.0, 0.0, 0.0)
    rpy: tuple = (0.0, 0.0, 0.0)  # radians

    def validate(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2 or img.dtype != np.uint8 or min(img.shape) < 2:
            raise ValueError(f"target image: expected a 2-D uint8 grey image, got {img.dtype} {img.shape}")
        if not (math.isfinite(self.pixel_size_m) and 0.0 < self.pixel_size_m < 0.1):
            raise ValueError(f"target pixel_size_m: expected 0 < size < 0.1 m, got {self.pixel_size_m!r}")
        if self.mount not in ("world", "tool"):
            raise ValueError(f"target mount: expected 'world' or 'tool', got {self.mount!r}")
        for key in ("position_m", "rpy"):
            v = np.asarray(getattr(self, key), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"target {key}: expected 3 finite numbers, got {getattr(self, key)!r}")

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the printed image [m]."""
        h, w = np.asarray(self.image).shape
        return w * self.pixel_size_m, h * self.pixel_size_m


#: half thickness of the target's box [m]; its printed face is the target plane
_TARGET_HALF_THICKNESS = 5e-4
#: the box's axes in the target frame (its centre lies half its thickness behind the printed face): x along
#: the image rows, y up the image (MuJoCo maps the texture's top row to the face's +y edge), z out of the
#: printed face
_R_TARGET_BOX = np.diag([1.0, -1.0, -1.0])


@dataclass
class WorldConfig:
    object_kind: str = "plane"  # "plane" | "sphere"
    position_m: tuple = (0.86, 0.0, 0.30)
    rpy: tuple = (0.0, 0.0, 0.0)  # radians
    sphere_radius_m: float = DEFAULT_SPHERE_RADIUS_M
    contact_stiffness: float = 46000.0  # N/m
    #: physical contact damping [N·s/m]; None: the DESIGN.md recipe b = 2√(s·d)/d, which gives
    #: B = b·d/((1−d)·A) ≈ 5.3 kN·s/m for this arm (SimWorld.contact_damping)
    contact_damping_nspm: float | None = None
    motion: str = "static"  # "static" | "constant_velocity" | "sinusoid"
    velocity_mps: tuple = (0.0, 0.0, 0.0)  # constant_velocity
    amplitude_m: tuple = (0.0, 0.0, 0.0)  # sinusoid
    frequency_hz: float = 0.0  # sinusoid
    #: the motion law runs from motion_start_s to motion_end_s (None: for ever) and the object rests at its
    #: ends outside that window (a push into the tool during the hold, for the safety tests)
    motion_start_s: float = 0.0
    motion_end_s: float | None = None
    #: rotation within the same law and window: constant_velocity turns at ``angular_velocity_rps`` [rad/s],
    #: sinusoid by the rotation vector ``rotation_amplitude_rad · sin(2π f τ)`` (base axes), both about the point
    #: ``rotation_center_m`` of the object's frame (None: its origin), which moves with the translation
    angular_velocity_rps: tuple = (0.0, 0.0, 0.0)
    rotation_amplitude_rad: tuple = (0.0, 0.0, 0.0)
    rotation_center_m: tuple | None = None
    timestep_s: float = 0.001
    home_height_m: float = 0.05  # home: tip this far above the object origin along z_o, stick along −z_o
    plate_half_size_m: tuple = (0.30, 0.20)
    camera: CameraPlacement = field(default_factory=CameraPlacement)
    backdrop: Backdrop = field(default_factory=Backdrop)
    servo: ServoConfig = field(default_factory=ServoConfig)
    ft: FTConfig = field(default_factory=FTConfig)
    cam: CameraConfig = field(default_factory=CameraConfig)
    #: more cameras (camera 1, 2, …): their placements and their simulated cameras' configs, one each
    #: (``camera`` and ``cam`` are camera 0's; the MuJoCo cameras are ``true_cam``, ``true_cam_1``, …)
    extra_cameras: tuple = ()
    extra_cams: tuple = ()
    target: CalibrationTarget | None = None
    #: the tool's load on the F/T sensor (None: the shipped stick's, 0.6 kg at (0, 0, 0.07) m in the sensor frame)
    tool_mass_kg: float | None = None
    tool_com_m: tuple | None = None

    @property
    def n_cameras(self) -> int:
        return 1 + len(self.extra_cameras)

    def placement(self, i: int = 0) -> CameraPlacement:
        """Camera ``i``'s placement (0: ``camera``)."""
        return self.camera if i == 0 else self.extra_cameras[i - 1]

    def cam_config(self, i: int = 0) -> CameraConfig:
        """Camera ``i``'s simulated camera (0: ``cam``)."""
        return self.cam if i == 0 else self.extra_cams[i - 1]

    def validate(self) -> None:
        if len(self.extra_cams) != len(self.extra_cameras):
            raise ValueError(f"extra_cams: expected one CameraConfig per extra camera ({len(self.extra_cameras)}), "
                             f"got {len(self.extra_cams)}")
        if self.object_kind not in ("plane", "sphere"):
            raise ValueError(f"object_kind: expected 'plane' or 'sphere', got {self.object_kind!r}")
        for key in ("position_m", "rpy", "velocity_mps", "amplitude_m", "angular_velocity_rps",
                    "rotation_amplitude_rad") + (("rotation_center_m",) if self.rotation_center_m is not None else ()):
            v = np.asarray(getattr(self, key), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{key}: expected 3 finite numbers, got {getattr(self, key)!r}")
        if self.motion not in ("static", "constant_velocity", "sinusoid"):
            raise ValueError(f"motion: expected static|constant_velocity|sinusoid, got {self.motion!r}")
        if not (self.contact_stiffness > 0 and math.isfinite(self.contact_stiffness)):
            raise ValueError(f"contact_stiffness: expected > 0 N/m, got {self.contact_stiffness}")
        if self.contact_damping_nspm is not None and not (
            math.isfinite(self.contact_damping_nspm) and self.contact_damping_nspm > 0
        ):
            raise ValueError(f"contact_damping_nspm: expected > 0 N·s/m or None, got {self.contact_damping_nspm}")
        if not (0 < self.timestep_s <= 0.005):
            raise ValueError(f"timestep_s: expected 0 < dt <= 0.005 s, got {self.timestep_s}")
        if self.object_kind == "sphere":
            dome_center_o(self.sphere_radius_m)  # raises with the reason
        if not (self.frequency_hz >= 0 and math.isfinite(self.frequency_hz)):
            raise ValueError(f"frequency_hz: expected >= 0, got {self.frequency_hz}")
        if not (math.isfinite(self.motion_start_s) and self.motion_start_s >= 0):
            raise ValueError(f"motion_start_s: expected a time >= 0 s, got {self.motion_start_s}")
        if self.motion_end_s is not None and not (math.isfinite(self.motion_end_s)
                                                  and self.motion_end_s > self.motion_start_s):
            raise ValueError(f"motion_end_s: expected a time after motion_start_s ({self.motion_start_s} s) or "
                             f"None, got {self.motion_end_s}")
        if not (isinstance(self.camera.multisamples, int) and 0 <= self.camera.multisamples <= 16):
            raise ValueError(f"camera multisamples: expected an integer 0 … 16, got {self.camera.multisamples!r}")
        self.backdrop.validate()
        self.servo.validate()
        if self.target is not None:
            self.target.validate()
        if self.tool_mass_kg is not None and not (math.isfinite(self.tool_mass_kg) and 0.0 < self.tool_mass_kg <= 20.0):
            raise ValueError(f"tool_mass_kg: expected 0 < mass <= 20 kg, got {self.tool_mass_kg!r}")
        if self.tool_com_m is not None:
            c = np.asarray(self.tool_com_m, dtype=float)
            if c.shape != (3,) or not np.all(np.isfinite(c)) or np.linalg.norm(c) > 1.0:
                raise ValueError(f"tool_com_m: expected 3 finite numbers within 1 m, got {self.tool_com_m!r}")


def arm_xml_path() -> str:
    """Path of the shipped arm model (pbvic/models/arm6.xml)."""
    import pbvic

    return os.path.join(os.path.dirname(pbvic.__file__), "models", "arm6.xml")


def _as_slice(idx) -> slice | np.ndarray:
    idx = np.asarray(idx, dtype=int)
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class SimWorld:
    """The compiled MuJoCo world plus the servo and the ground truth.

    Typical use (lockstep)::

        world = SimWorld(WorldConfig())
        clock, arm, ft, cam = make_devices(world)  # sim_backend.devices
        ...  arm.write(cmd); world.step()  ...
    """

    def __init__(self, cfg: WorldConfig | None = None):
        self.cfg = cfg = cfg if cfg is not None else WorldConfig()
        cfg.validate()
        self.arm_xml = arm_xml_path()
        spec = mujoco.MjSpec.from_file(self.arm_xml)
        self._build(spec)
        self.spec = spec
        self.m = spec.compile()
        self.d = mujoco.MjData(self.m)
        self._bind()
        self._set_contact_stiffness(cfg.contact_stiffness)
        # initial object pose and the home configuration
        self._p0 = np.asarray(cfg.position_m, dtype=float).copy()
        self._R0 = rpy_to_rot(cfg.rpy)
        self._q0 = rot_to_quat(self._R0)
        self.set_object_motion(cfg.motion, cfg.velocity_mps, cfg.amplitude_m, cfg.frequency_hz,
                               cfg.motion_start_s, cfg.motion_end_s, cfg.angular_velocity_rps,
                               cfg.rotation_amplitude_rad, cfg.rotation_center_m)
        self.d.mocap_pos[self._mocap] = self._p0
        self.d.mocap_quat[self._mocap] = self._q0
        self.home_q = self.home_configuration(cfg.home_height_m)
        self.servo = JointServo(self.m, self.d, cfg.servo, self.joint_ids, self.actuator_ids, self.dof_ids,
                                self.home_q)
        self._hooks: list = []
        self.reset()

    # ------------------------------------------------------------------ model construction
    def _build(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        spec.option.timestep = cfg.timestep_s
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.visual.quality.offsamples = int(cfg.camera.multisamples)
        spec.visual.quality.shadowsize = 0
        spec.visual.global_.offwidth = max([640] + [int(cfg.placement(i).width) for i in range(cfg.n_cameras)])
        spec.visual.global_.offheight = max([480] + [int(cfg.placement(i).height) for i in range(cfg.n_cameras)])
        spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
        spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
        spec.visual.headlight.specular = [0.0, 0.0, 0.0]
        spec.visual.map.znear = 0.01

        tool = spec.body("tool")
        if cfg.tool_mass_kg is not None:
            tool.mass = float(cfg.tool_mass_kg)
        if cfg.tool_com_m is not None:
            tool.ipos = [float(c) for c in cfg.tool_com_m]

        # only the tool sphere touches the object, through explicit pairs
        tip = spec.geom("tip_sphere")
        tip.contype = 0
        tip.conaffinity = 0

        # actuators + gravity compensation routed through them (counts against the torque limit)
        for name, tau in zip(ARM_JOINTS, cfg.servo.torque_limits):
            j = spec.joint(name)
            j.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
            j.actfrcrange = [-float(tau), float(tau)]
            j.actgravcomp = bool(cfg.servo.gravity_compensation)
            a = spec.add_actuator()
            a.name = f"servo_{name}"
            a.target = name
            a.trntype = mujoco.mjtTrn.mjTRN_JOINT
            a.set_to_position(kp=1.0, kv=0.0)
        if cfg.servo.gravity_compensation:
            for b in spec.bodies:
                if b.name != "world":
                    b.gravcomp = 1.0

        # F/T sensor pair at ft_site (force/torque the parent applies on the tool subtree, site frame)
        fs = spec.add_sensor()
        fs.name = "ft_force"
        fs.type = mujoco.mjtSensor.mjSENS_FORCE
        fs.objtype = mujoco.mjtObj.mjOBJ_SITE
        fs.objname = "ft_site"
        ts = spec.add_sensor()
        ts.name = "ft_torque"
        ts.type = mujoco.mjtSensor.mjSENS_TORQUE
        ts.objtype = mujoco.mjtObj.mjOBJ_SITE
        ts.objname = "ft_site"

        # object (mocap) body
        wb = spec.worldbody
        obj = wb.add_body()
        obj.name = "object"
        obj.mocap = True
        obj.pos = list(cfg.position_m)
        obj.quat = list(rot_to_quat(rpy_to_rot(cfg.rpy)))
        hx, hy = cfg.plate_half_size_m
        t = 0.01
        plate = obj.add_geom()
        plate.name = "object_plate"
        plate.type = mujoco.mjtGeom.mjGEOM_BOX
        plate.size = [hx, hy, t]
        plate.pos = [0.0, 0.0, -t]
        plate.rgba = list(SURFACE_RGBA)
        plate.contype = 0
        plate.conaffinity = 0
        plate.group = 0
        contact_geoms = ["object_plate"]
        if cfg.object_kind == "sphere":
            dome = obj.add_geom()
            dome.name = "object_dome"
            dome.type = mujoco.mjtGeom.mjGEOM_SPHERE
            dome.size = [cfg.sphere_radius_m, 0, 0]
            dome.pos = list(dome_center_o(cfg.sphere_radius_m))
            dome.rgba = list(SURFACE_RGBA)
            dome.contype = 0
            dome.conaffinity = 0
            contact_geoms.append("object_dome")
        rad = 0.5 * LANDMARK_DIAMETER_M
        half_thick = 1e-4
        for i, p in enumerate(PAPER_LANDMARKS_O):
            g = obj.add_geom()
            g.name = f"landmark_{i}"
            g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
            g.size = [rad, half_thick, 0]
            g.pos = [float(p[0]), float(p[1]), float(p[2]) + 1e-4 + half_thick]
            g.rgba = list(LANDMARK_RGBA)
            g.contype = 0
            g.conaffinity = 0
            g.group = 0
        # contact pairs (stiffness set after compiling, once efc_diagA is known)
        self._pair_names = []
        for gname in contact_geoms:
            pr = spec.add_pair()
            pr.name = f"tip_{gname}"
            pr.geomname1 = "tip_sphere"
            pr.geomname2 = gname
            pr.condim = 1
            pr.solimp = list(CONTACT_SOLIMP)
            pr.solref = [0.02, 1.0]
            pr.margin = 0.0
            pr.gap = 0.0
            self._pair_names.append(pr.name)

        # light and cameras
        cp = cfg.camera
        target = np.asarray(cp.target_m if cp.target_m is not None else cfg.position_m, dtype=float)
        for i in range(cfg.n_cameras):
            pl = cfg.placement(i)
            tgt = np.asarray(pl.target_m if pl.target_m is not None else cfg.position_m, dtype=float)
            el, az = pl.elevation, pl.azimuth
            cam_pos = tgt + pl.distance_m * np.array(
                [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
            )
            R_cam = _look_at(cam_pos, tgt)
            cam = wb.add_camera()
            cam.name = "true_cam" if i == 0 else f"true_cam_{i}"
            cam.pos = list(cam_pos)
            cam.quat = list(rot_to_quat(R_cam))
            cam.fovy = math.degrees(pl.fovy)
        light = wb.add_light()
        light.name = "key_light"
        light.pos = list(target + np.array([0.0, -0.6, 1.5]))
        light.dir = list(-np.array([0.0, -0.6, 1.5]) / np.linalg.norm([0.0, -0.6, 1.5]))
        light.diffuse = [0.5, 0.5, 0.5]
        light.ambient = [0.1, 0.1, 0.1]
        light.specular = [0.0, 0.0, 0.0]
        light.castshadow = False
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        self._build_backdrop(spec)
        if cfg.target is not None:
            self._build_target(spec, cfg.target)

    def _build_target(self, spec: mujoco.MjSpec, tg: CalibrationTarget) -> None:
        img = np.asarray(tg.image)
        tex = spec.add_texture()
        tex.name = "calibration_target"
        tex.type = mujoco.mjtTexture.mjTEXTURE_2D
        tex.height, tex.width = img.shape
        tex.nchannel = 3
        tex.data = np.repeat(img[:, :, None], 3, axis=2).tobytes()
        mat = spec.add_material()
        mat.name = "calibration_target"
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "calibration_target"
        mat.texuniform = False
        mat.texrepeat = [1.0, 1.0]  # the whole image once on each face
        mat.specular = 0.0
        mat.shininess = 0.0
        if tg.mount == "world":
            body = spec.worldbody.add_body()
            body.name = "calibration_target"
            body.mocap = True
            body.pos, body.quat = (list(v) for v in self._target_box_pose(tg.position_m, tg.rpy))
            pos, quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        else:
            body = spec.body("tool")
            pos, quat = (list(v) for v in self._target_box_pose(tg.position_m, tg.rpy))
        w, h = tg.size_m
        g = body.add_geom()
        g.name = "calibration_target"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [0.5 * w, 0.5 * h, _TARGET_HALF_THICKNESS]
        g.pos, g.quat = pos, quat
        g.material = "calibration_target"
        g.rgba = [1.0, 1.0, 1.0, 1.0]
        g.contype = 0
        g.conaffinity = 0
        g.mass = 0.0

    def _target_box_pose(self, position_m, rpy) -> tuple[np.ndarray, np.ndarray]:
        """Pose ``(pos, quat)`` of the target's box centre for a target frame at ``position_m``/``rpy``."""
        R = rpy_to_rot(rpy)
        w, h = self.cfg.target.size_m
        centre = np.asarray(position_m, dtype=float) + R @ np.array([0.5 * w, 0.5 * h, _TARGET_HALF_THICKNESS])
        return centre, rot_to_quat(R @ _R_TARGET_BOX)

    def _build_backdrop(self, spec: mujoco.MjSpec) -> None:
        bd = self.cfg.backdrop
        if any(bd.sky_rgb):
            sky = spec.add_texture()
            sky.name = "sky"
            sky.type = mujoco.mjtTexture.mjTEXTURE_SKYBOX
            sky.builtin = mujoco.mjtBuiltin.mjBUILTIN_FLAT
            sky.rgb1 = sky.rgb2 = [float(c) for c in bd.sky_rgb]  # flat: rgb2 is the bottom face
            sky.width = sky.height = 8
        if bd.floor_rgb is None:
            return
        floor = spec.worldbody.add_geom()
        floor.name = "floor"
        floor.type = mujoco.mjtGeom.mjGEOM_PLANE
        floor.size = [4.0, 4.0, 0.1]
        floor.pos = [0.0, 0.0, float(bd.floor_height_m)]
        floor.contype = 0
        floor.conaffinity = 0
        floor.rgba = [*(float(c) for c in bd.floor_rgb), 1.0]
        if bd.checker_rgb is not None:
            tex = spec.add_texture()
            tex.name = "floor_checker"
            tex.type = mujoco.mjtTexture.mjTEXTURE_2D
            tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER  # 2×2 squares per texture repeat
            tex.rgb1 = [float(c) for c in bd.floor_rgb]
            tex.rgb2 = [float(c) for c in bd.checker_rgb]
            tex.width = tex.height = 64
            mat = spec.add_material()
            mat.name = "floor_checker"
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_checker"
            mat.texuniform = True
            mat.texrepeat = [0.5 / bd.checker_size_m] * 2
            floor.material = "floor_checker"
            floor.rgba = [1.0, 1.0, 1.0, 1.0]

    def _bind(self) -> None:
        m = self.m
        self.joint_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINTS]
        self.qpos_adr = np.array([m.jnt_qposadr[j] for j in self.joint_ids], dtype=int)
        self.dof_ids = np.array([m.jnt_dofadr[j] for j in self.joint_ids], dtype=int)
        # contiguous index ranges as slices (no fancy-index copies in the hot path)
        self.qpos_slice = _as_slice(self.qpos_adr)
        self.dof_slice = _as_slice(self.dof_ids)
        self.dt_ns = int(round(m.opt.timestep * 1e9))
        self.actuator_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"servo_{n}") for n in ARM_JOINTS]
        self.q_lower = np.array([m.jnt_range[j, 0] for j in self.joint_ids])
        self.q_upper = np.array([m.jnt_range[j, 1] for j in self.joint_ids])
        self.tip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self.ft_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft_site")
        self.tool_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
        self.tip_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tip_sphere")
        self.tip_radius = float(m.geom_size[self.tip_geom, 0])
        self.object_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._mocap = int(m.body_mocapid[self.object_body])
        self.object_geoms = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
            for n in ("object_plate", "object_dome")
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) >= 0
        ]
        self.landmark_geoms = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"landmark_{i}") for i in range(len(PAPER_LANDMARKS_O))
        ]
        #: the MuJoCo camera of each camera (camera 0 first)
        self.camera_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "true_cam" if i == 0 else f"true_cam_{i}")
                           for i in range(self.cfg.n_cameras)]
        self.camera_id = self.camera_ids[0]
        self.target_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "calibration_target")
        tb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "calibration_target")
        self._target_mocap = int(m.body_mocapid[tb]) if tb >= 0 else -1
        self.pair_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_PAIR, n) for n in self._pair_names]
        fs = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
        ts = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
        self.ft_force_adr = int(m.sensor_adr[fs])
        self.ft_torque_adr = int(m.sensor_adr[ts])
        #: mass of everything on the tool side of the F/T sensor [kg]
        self.tool_mass = float(m.body_subtreemass[self.tool_body])
        # tool subtree centre of mass in the sensor (= tool body) frame
        self.tool_com_s = np.array(m.body_ipos[self.tool_body], dtype=float)
        self.gravity = np.array(m.opt.gravity, dtype=float)
        self._f6 = np.zeros(6)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))

    def _set_contact_stiffness(self, k: float) -> None:
        """solref = −s −b with s = k(1−d)A, b = 2√(s d)/d (DESIGN.md), A = the contact row's efc_diagA."""
        d_imp = CONTACT_SOLIMP[0]
        #: efc_diagA of a tip/object contact row: the tool body's translational inverse weight (the object
        #: is a mocap body, i.e. static, with zero inverse weight); verified against a press in the tests
        self.contact_diagA = float(self.m.body_invweight0[self.tool_body, 0]) + float(
            self.m.body_invweight0[self.object_body, 0]
        )
        s = k * (1.0 - d_imp) * self.contact_diagA
        if self.cfg.contact_damping_nspm is None:
            b = 2.0 * math.sqrt(s * d_imp) / d_imp
        else:
            b = float(self.cfg.contact_damping_nspm) * (1.0 - d_imp) * self.contact_diagA / d_imp
        #: damping of the contact [N·s/m]: f = k·depth + B·d(depth)/dt in slow motion (module docstring)
        self.contact_damping = b * d_imp / ((1.0 - d_imp) * self.contact_diagA)
        self.contact_solref = (-s, -b)
        for pid in self.pair_ids:
            self.m.pair_solref[pid, :2] = (-s, -b)
        self.contact_stiffness = float(k)

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray | None = None) -> None:
        """Time 0, arm at rest at ``q`` (default: home), servo holding it, object at its t=0 pose."""
        mujoco.mj_resetData(self.m, self.d)
        q = self.home_q if q is None else np.asarray(q, dtype=float)
        self.d.qpos[self.qpos_adr] = q
        self._update_object(0.0)
        self.servo.reset(q)
        self.steps = 0
        mujoco.mj_forward(self.m, self.d)

    @property
    def time(self) -> float:
        return float(self.d.time)

    @property
    def time_ns(self) -> int:
        return self.steps * self.dt_ns

    def add_step_hook(self, fn) -> None:
        """``fn(world)`` is called after every step (cameras capture their exposures there)."""
        self._hooks.append(fn)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps of ``timestep`` (1 ms): servo set-point, object motion, ``mj_step``, hooks."""
        m, d = self.m, self.d
        apply = self.servo.apply
        hooks = self._hooks
        step = mujoco.mj_step
        for _ in range(n):
            apply()
            if self._moving:
                self._update_object((self.steps + 1) * self.m.opt.timestep)
            step(m, d)
            self.steps += 1
            for h in hooks:
                h(self)

    # ------------------------------------------------------------------ object motion / ground truth
    def set_object_motion(self, kind: str = "static", velocity_mps=(0.0, 0.0, 0.0), amplitude_m=(0.0, 0.0, 0.0),
                          frequency_hz: float = 0.0, start_s: float = 0.0, end_s: float | None = None,
                          angular_velocity_rps=(0.0, 0.0, 0.0), rotation_amplitude_rad=(0.0, 0.0, 0.0),
                          rotation_center_m=None) -> None:
        """Object motion with ``τ = clamp(t − start_s, 0, end_s − start_s)`` (``τ = t`` by default): static;
        ``constant_velocity`` translates by ``v τ`` and turns by the rotation vector ``ω τ``; ``sinusoid`` by
        ``A sin(2π f τ)`` and ``A_φ sin(2π f τ)`` (base axes). The rotation is about the point
        ``rotation_center_m`` of the object's frame (its origin by default), which moves with the translation:
        ``R(τ) = exp(φ(τ)) R0``, ``p(τ) = c(τ) − R(τ) c_o`` with ``c(τ) = p0 + R0 c_o + translation(τ)``."""
        if kind not in ("static", "constant_velocity", "sinusoid"):
            raise ValueError(f"motion: expected static|constant_velocity|sinusoid, got {kind!r}")
        end = math.inf if end_s is None else float(end_s)
        if not (0.0 <= start_s < end):
            raise ValueError(f"motion window: expected 0 <= start_s < end_s, got {start_s}, {end_s}")
        self._t_start = float(start_s)
        self._t_span = end - self._t_start
        self._windowed = self._t_start > 0.0 or end < math.inf
        self._motion = kind
        self._vel = np.asarray(velocity_mps, dtype=float).copy()
        self._amp = np.asarray(amplitude_m, dtype=float).copy()
        self._freq = float(frequency_hz)
        self._omega = np.asarray(angular_velocity_rps, dtype=float).copy()
        self._amp_rot = np.asarray(rotation_amplitude_rad, dtype=float).copy()
        self._c_o = np.zeros(3) if rotation_center_m is None else np.asarray(rotation_center_m, dtype=float).copy()
        # a law without rotation keeps the orientation and the translation's floats exactly as they were
        rot = self._omega if kind == "constant_velocity" else self._amp_rot if kind == "sinusoid" else np.zeros(3)
        self._rotating = bool(np.any(rot != 0.0))
        self._moving = kind != "static"
        self._pbuf = np.zeros(3)

    def set_object_pose(self, position_m, rpy) -> None:
        """Move the object to a new initial pose (``position_m`` [m], ``rpy`` [rad]) without rebuilding the
        world (detection tests render one world at many poses); its motion law now starts from there."""
        p = np.asarray(position_m, dtype=float)
        a = np.asarray(rpy, dtype=float)
        if p.shape != (3,) or a.shape != (3,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(a))):
            raise ValueError(f"set_object_pose: expected 3 finite numbers each, got {position_m!r}, {rpy!r}")
        self._p0 = p.copy()
        self._R0 = rpy_to_rot(a)
        self._q0 = rot_to_quat(self._R0)
        self._update_object(self.time)
        mujoco.mj_forward(self.m, self.d)

    def _motion_time(self, t: float) -> float:
        """``τ`` of the motion law at time ``t`` (``t`` itself without a window: the same floats as ever)."""
        if not self._windowed:
            return t
        return min(max(t - self._t_start, 0.0), self._t_span)

    def object_position(self, t: float) -> np.ndarray:
        """Ground truth: the object's origin in the base at time ``t`` [m]."""
        if self._rotating:
            return self.object_pose(t)[0]
        return self._translated(t)

    def _translated(self, t: float) -> np.ndarray:
        """The origin moved by the law's translation alone (its rotation left out)."""
        t = self._motion_time(t)
        if self._motion == "constant_velocity":
            return self._p0 + self._vel * t
        if self._motion == "sinusoid":
            return self._p0 + self._amp * math.sin(2.0 * math.pi * self._freq * t)
        return self._p0.copy()

    @property
    def rotates(self) -> bool:
        """Whether the motion law turns the object (its orientation is then ``object_pose(t)``'s, not fixed)."""
        return self._rotating

    def _rotation(self, tau: float) -> np.ndarray:
        """The rotation vector ``φ(τ)`` of the law (base axes)."""
        if self._motion == "constant_velocity":
            return self._omega * tau
        return self._amp_rot * math.sin(2.0 * math.pi * self._freq * tau)

    def object_pose(self, t: float | None = None):
        """Ground-truth object pose at time ``t`` (default: now): ``(p [m], quat [w,x,y,z], R)`` in base."""
        t = self.time if t is None else float(t)
        if not self._rotating:
            return self._translated(t), self._q0.copy(), self._R0.copy()
        q = quat_mul(quat_exp(self._rotation(self._motion_time(t))), self._q0)
        R = quat_to_rot(q)
        c = self._translated(t) + self._R0 @ self._c_o
        return c - R @ self._c_o, q, R

    def object_twist(self, t: float | None = None):
        """Ground-truth velocity of the object at time ``t`` (default: now): ``(v [m/s] of its origin, ω
        [rad/s])`` in base (zero outside the motion's window: it rests there)."""
        t = self.time if t is None else float(t)
        zero = np.zeros(3)
        if self._windowed and not self._t_start < t < self._t_start + self._t_span:
            return zero, zero.copy()
        if self._motion == "constant_velocity":
            v, w = self._vel.copy(), self._omega.copy()
        elif self._motion == "sinusoid":
            k = 2.0 * math.pi * self._freq * math.cos(2.0 * math.pi * self._freq * self._motion_time(t))
            v, w = self._amp * k, self._amp_rot * k
        else:
            return zero, zero.copy()
        if not self._rotating:
            return v, zero
        # the origin turns about the rotation centre (φ keeps its axis: ω = φ̇)
        return v - np.cross(w, self.object_pose(t)[2] @ self._c_o), w

    def object_T(self, t: float | None = None) -> np.ndarray:
        p, _, R = self.object_pose(t)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p
        return T

    def set_target_pose(self, position_m, rpy) -> None:
        """Move the free calibration target: its frame (:class:`CalibrationTarget`) to ``position_m`` [m],
        ``rpy`` [rad] in the base."""
        if self._target_mocap < 0:
            raise ValueError("set_target_pose: the world has no free calibration target (target mount 'world')")
        p = np.asarray(position_m, dtype=float)
        a = np.asarray(rpy, dtype=float)
        if p.shape != (3,) or a.shape != (3,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(a))):
            raise ValueError(f"set_target_pose: expected 3 finite numbers each, got {position_m!r}, {rpy!r}")
        pos, quat = self._target_box_pose(p, a)
        self.d.mocap_pos[self._target_mocap] = pos
        self.d.mocap_quat[self._target_mocap] = quat
        mujoco.mj_forward(self.m, self.d)

    def target_T(self) -> np.ndarray:
        """Ground truth: the calibration target's frame in the base (4×4) at the current state."""
        if self.target_geom < 0:
            raise ValueError("target_T: the world has no calibration target")
        R_box = self.d.geom_xmat[self.target_geom].reshape(3, 3)
        R = R_box @ _R_TARGET_BOX.T
        w, h = self.cfg.target.size_m
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.d.geom_xpos[self.target_geom] - R @ np.array([0.5 * w, 0.5 * h, _TARGET_HALF_THICKNESS])
        return T

    def _update_object(self, t: float) -> None:
        if self._rotating:
            p, q, _ = self.object_pose(t)
            self.d.mocap_pos[self._mocap] = p
            self.d.mocap_quat[self._mocap] = q
            return
        t = self._motion_time(t)
        mp = self.d.mocap_pos[self._mocap]
        if self._motion == "constant_velocity":
            np.multiply(self._vel, t, out=self._pbuf)
            np.add(self._p0, self._pbuf, out=mp)
        elif self._motion == "sinusoid":
            np.multiply(self._amp, math.sin(2.0 * math.pi * self._freq * t), out=self._pbuf)
            np.add(self._p0, self._pbuf, out=mp)
        else:
            mp[:] = self._p0
        self.d.mocap_quat[self._mocap] = self._q0

    def _tip_contacts(self):
        d = self.d
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 == self.tip_geom or c.geom2 == self.tip_geom:
                yield i, c

    def true_contact_wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """Contact wrench of the environment on the robot, in base: ``(force [N], torque about the tip
        centre [N·m])``. Zero out of contact."""
        f = np.zeros(3)
        tau = np.zeros(3)
        p_tip = self.d.site_xpos[self.tip_site]
        for i, c in self._tip_contacts():
            mujoco.mj_contactForce(self.m, self.d, i, self._f6)
            frame = c.frame.reshape(3, 3)  # rows: contact axes in world; x = normal from geom1 to geom2
            # mj_contactForce: in the contact frame, normal (x) from geom1 to geom2, a positive normal
            # force pushes the geoms apart; in world axes fw is the force geom1 exerts on geom2
            # (checked by the press tests: pressing down, the force on the tip points up)
            fw = frame.T @ self._f6[:3]
            fw_on_tip = -fw if c.geom1 == self.tip_geom else fw
            f += fw_on_tip
            tau += np.cross(c.pos - p_tip, fw_on_tip)
        return f, tau

    def true_contact_force(self, out: np.ndarray) -> np.ndarray:
        """The force part of :meth:`true_contact_wrench`, written into ``out`` (3,): the per-step ground
        truth of the lockstep runner, without the torque's cross products."""
        out[:] = self.true_contact_force_xyz()
        return out

    def true_contact_force_xyz(self) -> tuple[float, float, float]:
        """:meth:`true_contact_force` as three floats (the lockstep runner logs them in a list)."""
        d = self.d
        ncon = d.ncon
        if ncon == 0:
            return 0.0, 0.0, 0.0
        tip = self.tip_geom
        # the contact list's columns once: each d.contact[i] and each of its fields builds new objects
        con = d.contact
        geoms = con.geom.tolist()
        frames = None
        f6 = self._f6
        o0 = o1 = o2 = 0.0
        for i in range(ncon):
            g1, g2 = geoms[i]
            if g1 != tip and g2 != tip:
                continue
            if frames is None:
                frames = con.frame.tolist()
            mujoco.mj_contactForce(self.m, d, i, f6)
            a, b, c = f6.tolist()[:3]
            F = frames[i]  # rows: the contact axes in world
            # fw = frameᵀ f, the force geom1 exerts on geom2, summed in the order numpy's f @ frame sums
            # (bit-identical to it; float math on a 3×3 is several times cheaper than the ufunc call)
            w0 = a * F[0] + b * F[3] + c * F[6]
            w1 = a * F[1] + b * F[4] + c * F[7]
            w2 = a * F[2] + b * F[5] + c * F[8]
            if g1 == tip:
                o0 -= w0
                o1 -= w1
                o2 -= w2
            else:
                o0 += w0
                o1 += w1
                o2 += w2
        return o0, o1, o2

    def contact_depth(self) -> float:
        """Penetration of the tool sphere into the object [m] from the geometry (≥ 0 inside, < 0 gap)."""
        p_tip = self.d.site_xpos[self.tip_site]
        p, _, R = self.object_pose()
        po = R.T @ (p_tip - p)
        depth_plane = self.tip_radius - po[2]
        if self.cfg.object_kind == "sphere":
            c = dome_center_o(self.cfg.sphere_radius_m)
            depth_dome = self.cfg.sphere_radius_m + self.tip_radius - float(np.linalg.norm(po - c))
            return max(depth_plane, depth_dome)
        return float(depth_plane)

    # ------------------------------------------------------------------ kinematics
    def q(self) -> np.ndarray:
        return self.d.qpos[self.qpos_adr].copy()

    def dq(self) -> np.ndarray:
        return self.d.qvel[self.dof_ids].copy()

    def tip_pose(self, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(p, R)`` of the tip site in base (at ``q`` if given: uses a scratch MjData)."""
        if q is None:
            return self.d.site_xpos[self.tip_site].copy(), self.d.site_xmat[self.tip_site].reshape(3, 3).copy()
        d = self._scratch()
        d.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.m, d)
        return d.site_xpos[self.tip_site].copy(), d.site_xmat[self.tip_site].reshape(3, 3).copy()

    def tip_jacobian(self, q: np.ndarray | None = None) -> np.ndarray:
        """6×6 world-aligned ``[jacp; jacr]`` of the tip site over the arm joints."""
        if q is None:
            d = self.d
        else:
            d = self._scratch()
            d.qpos[self.qpos_adr] = q
            mujoco.mj_kinematics(self.m, d)
            mujoco.mj_comPos(self.m, d)
        mujoco.mj_jacSite(self.m, d, self._jacp, self._jacr, self.tip_site)
        return np.vstack([self._jacp[:, self.dof_ids], self._jacr[:, self.dof_ids]])

    def _scratch(self) -> mujoco.MjData:
        if not hasattr(self, "_dscratch"):
            self._dscratch = mujoco.MjData(self.m)
        return self._dscratch

    def ik(self, p_tip, R_tip, q_seed=None, tol: float = 1e-12) -> tuple[np.ndarray, float]:
        """Numeric IK of the tip pose (scipy least squares on MuJoCo FK, within joint limits).
        Returns ``(q, residual norm)``; for set-up only, not a hot path."""
        p_tip = np.asarray(p_tip, dtype=float)
        R_tip = np.asarray(R_tip, dtype=float)
        if q_seed is None:
            q_seed = IK_SEED

        def res(q):
            p, R = self.tip_pose(q)
            # R_tip^T R - I: zero only at the target orientation. The skew part alone (sin of the error
            # angle) is zero at a half turn too, and plates turned by more than 90° converged there.
            return np.concatenate([p - p_tip, 0.3 * (R_tip.T @ R - np.eye(3)).ravel()])

        lo, hi = self.q_lower + 1e-6, self.q_upper - 1e-6
        x0 = np.clip(np.asarray(q_seed, dtype=float), lo, hi)
        sol = least_squares(res, x0, bounds=(lo, hi), xtol=tol, ftol=tol, gtol=tol, max_nfev=2000)
        return sol.x, float(np.linalg.norm(res(sol.x)))

    def tip_target(self, height_m: float, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Tip pose ``height_m`` above the object origin along ``z_o`` (for the sphere: above the dome's
        top), stick along −z_o, tool x towards the base (R = R_o·diag(−1, 1, −1))."""
        p, _, R = self.object_pose(t)
        top = 0.0
        if self.cfg.object_kind == "sphere":
            top = 0.5 * self.cfg.sphere_radius_m
        p_tip = p + R @ np.array([0.0, 0.0, top + self.tip_radius + height_m])
        return p_tip, R @ np.diag([-1.0, 1.0, -1.0])

    def home_configuration(self, height_m: float = 0.05, q_seed=None) -> np.ndarray:
        """Joint configuration with the tool sphere's surface ``height_m`` above the object surface at the
        object origin (negative: below, i.e. a commanded penetration), stick along −z_o."""
        p, R = self.tip_target(height_m)
        seed = np.array(IK_SEED if q_seed is None else q_seed, dtype=float)
        best = None
        # from one seed the solver may stop at a local minimum a half turn of the wrist away (a plate turned by
        # ~180°): the wrist's other branches as seeds too
        for d4, d6 in ((0.0, 0.0), (math.pi, 0.0), (-math.pi, 0.0), (0.0, math.pi), (0.0, -math.pi)):
            q, r = self.ik(p, R, q_seed=seed + np.array([0.0, 0.0, 0.0, d4, 0.0, d6]))
            if r <= 1e-7:
                return q
            best = r if best is None else min(best, r)
        raise ValueError(f"home configuration: tip pose {p} not reachable (IK residual {best:.3g})")

    def grav_torque(self) -> np.ndarray:
        """Gravity torque the servo feeds forward at the current state [N·m]."""
        return self.d.qfrc_gravcomp[self.dof_ids].copy()

    def occluded(self, eye: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(n,) bool: which of ``points`` (base frame) something other than the object hides from ``eye``, at
        the current state; rays against the geoms the renderer draws (groups 0-2)."""
        eye = np.asarray(eye, dtype=float)
        geom = np.zeros(1, dtype=np.int32)
        out = np.zeros(len(points), dtype=bool)
        V = np.asarray(points, dtype=float) - eye  # the rays, row by row as p − eye
        for i in range(len(V)):
            v = V[i]
            dist = math.sqrt(v.dot(v))  # = np.linalg.norm(v) (its sqrt(x·x), without its checks)
            x = mujoco.mj_ray(self.m, self.d, eye, v / dist, _RENDERED_GROUPS, 1, self.object_body, geom)
            out[i] = 0.0 <= x < dist - 1e-4
        return out

    @property
    def n_cameras(self) -> int:
        return len(self.camera_ids)

    def true_camera(self, i: int = 0):
        """Camera ``i``'s true camera (OpenCV convention), see sim_backend.camera.TrueCamera."""
        from sim_backend.camera import true_camera

        mujoco.mj_forward(self.m, self._scratch_cam())
        pl = self.cfg.placement(i)
        return true_camera(self.m, self._dcam, self.camera_ids[i], pl.width, pl.height)

    def _scratch_cam(self) -> mujoco.MjData:
        if not hasattr(self, "_dcam"):
            self._dcam = mujoco.MjData(self.m)
        return self._dcam
