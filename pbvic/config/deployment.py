"""The deployment part: what a cell needs beyond the shared sections — the robot's name (its Zenoh key space
``pbvic/<robot>/…``), its kinematic model and tool, the calibrated camera, the object's shape, the devices by
kind (each with its own typed section), the Zenoh endpoints and the real-time settings. A simulation
deployment adds ``[simulation]``: the scenario whose MuJoCo world serves the devices' real wire protocols on
loopback (sim_backend/hardware.py).

Example (the paper's cell, ``deploy/config/robot-c4g.toml``)::

    robot = "comau"
    [tool]               mass_kg = 0.6   com_m = [0, 0, 0.07]   tip_radius_m = 0.01
    [camera]             width = 640  height = 480  fx = 579.4 ... position_m = [...]  rpy_deg = [...]
    [devices.arm]        kind = "c4g"      port = 1000   controller_host = "192.168.1.2"
    [devices.ft]         kind = "netft"    host = "192.168.1.1"
    [devices.camera]     kind = "opencv"   source = "/dev/video0"
    [zenoh]              listen = ["tcp/0.0.0.0:7447"]  allow_remote = true
                         acl_file = "../zenoh/access-control.json5"  users_file = "../zenoh/users.example.txt"
    [realtime]           control_priority = 80  control_cpus = [1]  lock_memory = true
    [lifecycle]          mode = "service"  start = "inactive"

Device sections name the driver's own keyword arguments (drivers/…): a key the driver does not have is an
error that names it, so a section is documented by its driver's docstring.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import Field, StrictBool, ValidationError, field_validator, model_validator

from .base import (ConfigError, FiniteFloat, NonNegFloat, PositiveFloat, Vec3, _Strict, format_validation_error,
                   read_toml)
from .stack import StackConfig, stack_problems
from pbvic.netaddr import ip_literal, is_loopback_endpoint, is_loopback_host

__all__ = ["ToolConfig", "CameraCalibrationConfig", "ObjectModelConfig", "C4GArmConfig", "RSIArmConfig",
           "SimArmConfig", "NetFTConfig", "CanFTConfig", "SimFTConfig", "OpenCVCameraConfig", "ZenohCameraConfig",
           "SimCameraConfig", "DevicesConfig", "ZenohConfig", "RealtimeConfig", "SimulationConfig", "LifecycleConfig",
           "ProcessesConfig", "SIM_ADDRESSES",
           "Deployment",
           "parse_deployment", "load_deployment", "read_password"]

Port = Annotated[int, Field(ge=0, le=65535)]
SourcePort = Annotated[int, Field(ge=1, le=65535)]  # a sender's port (0 is nobody's)
Priority = Annotated[int, Field(ge=0, le=99)]


class ToolConfig(_Strict):
    """The tool on the F/T sensor (defaults: the shipped model's stick, pbvic.runtime.stack.builder.SHIPPED_TOOL):
    mass and centre of gravity in the sensor frame for the gravity compensation, the tip sphere's radius."""

    mass_kg: NonNegFloat = 0.6
    com_m: Vec3 = (0.0, 0.0, 0.07)
    tip_radius_m: NonNegFloat = 0.01


class CameraCalibrationConfig(_Strict):
    """The calibrated camera the estimator uses (OpenCV pixel convention): intrinsics, distortion
    ``(k1, k2, p1, p2, k3)`` and its pose in the robot base, ``position_m`` and ``rpy_deg`` of the OpenCV
    camera frame (z along the optical axis, y down); ``period_ms`` the frame period."""

    width: Annotated[int, Field(ge=64, le=8192)]
    height: Annotated[int, Field(ge=48, le=8192)]
    fx: PositiveFloat
    fy: PositiveFloat
    cx: FiniteFloat
    cy: FiniteFloat
    distortion: tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0, 0.0, 0.0)
    position_m: Vec3
    rpy_deg: Vec3
    period_ms: Annotated[int, Field(ge=5, le=1000)] = 38

    def camera_model(self):
        from pbvic.spatial import rpy_to_rot
        from pbvic.vision.camera import CameraModel

        T = np.eye(4)
        T[:3, :3] = rpy_to_rot(np.radians(self.rpy_deg))
        T[:3, 3] = self.position_m
        return CameraModel(self.fx, self.fy, self.cx, self.cy, self.width, self.height, T, tuple(self.distortion))


class ObjectModelConfig(_Strict):
    """What the estimator knows of the object before it sees it: its shape and the cell's nominal pose of
    it (``rpy_deg`` resolves the landmark pattern's 180° symmetry at start-up; ``position_m`` sizes the
    landmark detector)."""

    kind: Literal["plane", "sphere"] = "plane"
    radius_m: Annotated[float, Field(gt=0, le=0.10, allow_inf_nan=False)] = 0.10
    position_m: Vec3 = (0.86, 0.0, 0.30)
    rpy_deg: Vec3 = (0.0, 0.0, 0.0)


# --- devices by kind ----------------------------------------------------------------------------------------
class _Device(_Strict):
    #: keys of a section that are not the driver's keyword arguments
    _not_kwargs: tuple = ("kind",)

    def driver_key(self) -> str:
        """The section's entry in the device registry (pbvic/devices.py): its kind."""
        return self.kind

    def driver_kwargs(self) -> dict:
        return {k: v for k, v in self.model_dump().items() if k not in self._not_kwargs and v is not None}


class _ControllerClockedArm(_Device):
    """An arm whose controller calls this PC (UDP, no authentication): ``host``/``port`` are what the PC binds,
    ``controller_host`` (an IPv4 literal) and optionally ``controller_port`` the only sender it answers; every
    datagram from another address is dropped and counted (``refused_sources``). Listening beyond loopback
    (a wildcard or a network address) without ``controller_host`` is refused outside a simulation
    (:func:`parse_deployment`)."""

    host: str = "0.0.0.0"
    controller_host: str | None = None
    controller_port: SourcePort | None = None

    @field_validator("controller_host")
    @classmethod
    def _controller_host(cls, v):
        if v is None:
            return v
        ip = ip_literal(v)
        if ip is None or ip.version != 4 or ip.is_unspecified or ip.is_multicast:
            raise ValueError(f"expected the controller's IPv4 address (e.g. '192.168.1.2'), got {v!r}")
        return str(ip)


class C4GArmConfig(_ControllerClockedArm):
    """Comau C4G Open (drivers/c4g.py, PROTOCOLS.md §3.1): the PC is the UDP server the controller calls."""

    kind: Literal["c4g"]
    port: Port = 1000
    arm_index: Annotated[int, Field(ge=1, le=4)] = 1
    byte_order: Literal["little", "big"] = "little"
    axis_map_base: Literal[0, 1] = 0
    motor_per_joint_rad: list[list[FiniteFloat]] | None = None  # the motor/joint matrix (rows: axes)
    velocity_unit: Literal["rotations_per_sample", "rotations_per_second"] = "rotations_per_sample"
    #: "inline": the control process computes each reply in the thread that received the state (no receive
    #: thread competing for the GIL); "thread": the driver's own responder thread answers with the last command
    responder: Literal["inline", "thread"] = "inline"
    deadline_s: PositiveFloat = 0.002
    lost_after_s: PositiveFloat = 0.1
    # a controller that does not answer is a clear error within 5 s (the driver's own default waits 10)
    handshake_timeout_s: PositiveFloat = 5.0
    open_mode_timeout_s: PositiveFloat = 10.0


class RSIArmConfig(_ControllerClockedArm):
    """KUKA RSI (drivers/rsi.py, PROTOCOLS.md §3.2): the PC answers the controller's <Rob> every 4 ms."""

    kind: Literal["rsi"]
    port: Port = 49152
    period_s: Annotated[float, Field(gt=0, le=0.012)] = 0.004
    sen_type: str = "ImFree"
    corr_lower_deg: FiniteFloat = -10.0
    corr_upper_deg: FiniteFloat = 10.0
    responder: Literal["inline", "thread"] = "inline"  # as for the C4G
    lost_after_s: PositiveFloat = 0.1
    connect_timeout_s: PositiveFloat = 5.0


class SimArmConfig(_Device):
    """The lockstep simulation's arm (sim_backend), for configs run by the lockstep runner."""

    kind: Literal["sim"]


class NetFTConfig(_Device):
    """ATI Net F/T (drivers/netft.py): RDT over UDP, calibration over HTTP. ``range_force_N`` and
    ``range_torque_Nm`` are the sensor's calibrated ranges (the press and the safety limits must stay inside
    them), not driver arguments."""

    _not_kwargs = ("kind", "range_force_N", "range_torque_Nm")
    kind: Literal["netft"]
    host: str = "192.168.1.1"
    rdt_port: Port = 49152
    http_port: Port = 80
    calibration_path: str = "/netftapi2.xml"
    rate_hz: PositiveFloat = 1000.0
    local_host: str = "0.0.0.0"
    local_port: Port = 0
    #: "read": the control thread drains the socket on each read (no receive thread); "thread": a thread takes
    #: each record as it arrives
    poll: Literal["read", "thread"] = "read"
    stale_after_s: PositiveFloat = 0.003
    lost_after_s: PositiveFloat = 0.5
    range_force_N: PositiveFloat = 130.0
    range_torque_Nm: PositiveFloat = 10.0


class CanFTConfig(_Device):
    """ATI Net CANbus OEM F/T (drivers/can_ft.py) on any python-can interface: ``interface`` and ``channel``
    as python-can names them (``socketcan`` / ``can0`` on the robot PC's adapter). ``interface =
    "socketcand"`` reaches a bus served over TCP by socketcand (another host's adapter, or the simulated
    cell): ``host`` and ``port`` are then the server's address."""

    _not_kwargs = ("kind", "range_force_N", "range_torque_Nm", "host", "port")
    kind: Literal["can_ft"]
    interface: str = "socketcan"
    channel: str = "can0"
    host: str | None = None
    port: Port | None = None
    bitrate: Annotated[int, Field(gt=0)] = 1_000_000
    base_id: Annotated[int, Field(ge=0, le=0x7F)] = 0x20
    rate_hz: PositiveFloat = 1000.0
    poll: Literal["read", "thread"] = "read"  # as for the Net F/T
    stale_after_s: PositiveFloat = 0.003
    lost_after_s: PositiveFloat = 0.5
    range_force_N: PositiveFloat = 130.0
    range_torque_Nm: PositiveFloat = 10.0

    @model_validator(mode="after")
    def _server_for_socketcand(self):
        if self.interface == "socketcand" and (self.host is None or self.port is None):
            raise ValueError("interface 'socketcand': give host and port (the socketcand server's address)")
        if self.interface != "socketcand" and (self.host is not None or self.port is not None):
            raise ValueError(f"host, port: only for interface = 'socketcand' (interface is {self.interface!r})")
        return self

    def driver_kwargs(self) -> dict:
        kw = super().driver_kwargs()
        if self.interface == "socketcand":  # low-latency TCP both ways (TCP_NODELAY, TCP_QUICKACK)
            kw["bus_kwargs"] = {"host": self.host, "port": self.port, "tcp_tune": True}
        return kw


class SimFTConfig(_Device):
    _not_kwargs = ("kind", "range_force_N", "range_torque_Nm")
    kind: Literal["sim"]
    range_force_N: PositiveFloat = 130.0
    range_torque_Nm: PositiveFloat = 10.0


class OpenCVCameraConfig(_Device):
    """A frame grabber through OpenCV (drivers/opencv_grabber.py): a device index, a V4L2 path, a video
    file, a GStreamer pipeline or a network stream (an IP camera's ``http://…`` MJPEG, ``rtsp://…``);
    ``latency_s``: a network stream's frames are stamped at arrival minus this (the camera's own delay).
    ``stamps``: the clock of its frames' stamps (pbvic/wire/timebase.py): grabbed by the estimation
    process, they are in its host's clock, always ("local")."""

    _not_kwargs = ("kind", "stamps")
    kind: Literal["opencv"]
    stamps: Literal["local"] = "local"
    source: int | str
    grayscale: bool = True
    playback: Literal["realtime", "fast"] = "realtime"  # the driver's names (drivers/opencv_grabber.py)
    loop: bool = False
    fps: PositiveFloat | None = None
    width: Annotated[int, Field(gt=0)] | None = None
    height: Annotated[int, Field(gt=0)] | None = None
    lost_after_s: PositiveFloat = 1.0
    latency_s: Annotated[float, Field(ge=0, le=1.0)] | None = None


class ZenohCameraConfig(_Device):
    """A camera node publishing on ``pbvic/<robot>/camera/…`` (drivers/zenoh_frames.py): ``payload`` says
    whether it sends images or the landmark points it found (a smart camera). ``stamps``: the clock of its
    stamps (pbvic/wire/timebase.py): "robot" for a node on the robot PC (the simulated cell's), "local"
    for one on the estimation host."""

    _not_kwargs = ("kind", "payload", "stamps")
    kind: Literal["zenoh"]
    payload: Literal["image", "features"] = "image"
    stamps: Literal["robot", "local"] = "robot"
    lost_after_s: PositiveFloat = 1.0

    def driver_key(self) -> str:
        return "zenoh" if self.payload == "image" else "zenoh_features"


class SimCameraConfig(_Device):
    kind: Literal["sim"]


def _device(*types):
    return Annotated[Union[types], Field(discriminator="kind")]


class DevicesConfig(_Strict):
    arm: _device(C4GArmConfig, RSIArmConfig, SimArmConfig)
    ft: _device(NetFTConfig, CanFTConfig, SimFTConfig)
    camera: _device(OpenCVCameraConfig, ZenohCameraConfig, SimCameraConfig)

    @model_validator(mode="after")
    def _buildable(self):
        # a kind is accepted only if the device registry builds it (pbvic.devices, imported here
        # lazily: the registry imports pbvic.config)
        from pbvic.devices import REGISTRY

        for role in ("arm", "ft", "camera"):
            kind = getattr(self, role).kind
            if (role, kind) not in REGISTRY:
                known = ", ".join(sorted(k for r, k in REGISTRY if r == role))
                raise ValueError(f"{role}.kind: no driver for {kind!r} in the device registry (known: {known})")
        return self


#: the Zenoh protocols whose address is <host>:<port>
_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


class ZenohConfig(_Strict):
    """The deployment's Zenoh session: explicit endpoints only (no multicast scouting); endpoints that leave
    the host must be allowed explicitly.

    Access (pbvic/config/access.py, deploy/zenoh/): ``users_file`` makes the supervisor's listener accept
    only sessions that authenticate with a user and password of that file (the stack's own processes get
    the reserved user ``pbvic``); ``acl_file`` then says what each identity may do. ``user`` and
    ``password_file`` (a file holding the password) are what this deployment's sessions present to a
    router that checks them (one its ``connect`` endpoints name). Paths are relative to the config file.

    A session that listens beyond loopback needs both ``users_file`` and ``acl_file``, and ``users_file``
    needs ``acl_file`` (authenticated users with no rules would all be allowed everything), unless
    ``insecure = true`` says so explicitly (the supervisor then warns at every start, :meth:`warnings`).

    TLS (``tls/<host>:<port>`` endpoints, Zenoh's ``transport/link/tls``; ``pbvic certs make`` makes a cell's
    CA and certificates): a ``tls/`` listener needs ``tls_certificate`` and ``tls_private_key`` (the
    server's, signed by the cell CA); a ``tls/`` connector needs ``tls_root_ca`` (the cell CA that signed
    the server); ``tls_client_auth = true`` (mutual TLS) makes the listener accept only clients whose
    certificate the cell CA signed, and this session present its own certificate when it connects."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    connect: list[str] = []
    allow_remote: bool = False
    user: str | None = None
    password_file: str | None = None
    users_file: str | None = None
    acl_file: str | None = None
    insecure: bool = False
    tls_root_ca: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None
    tls_client_auth: bool = False

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v):
        for e in v:
            if not re.fullmatch(r"[a-z][a-z0-9-]*/\S+", e):
                raise ValueError(f"bad endpoint {e!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
            proto, _, address = e.partition("/")
            if proto in _PORT_PROTOCOLS:  # host:port — zenoh would only say so when the session opens
                port = re.split(r"[?#]", address, maxsplit=1)[0].rpartition(":")[2]  # before metadata/config
                if not port.isdigit() or int(port) > 65535:
                    raise ValueError(f"bad endpoint {e!r}: expected <host>:<port> with a port 0..65535 "
                                     f"(0: a free one), got {port!r}")
        return v

    @field_validator("user")
    @classmethod
    def _user(cls, v):
        if v is not None and (not v or ":" in v or any(c.isspace() for c in v)):
            raise ValueError("expected a user name without ':' or white space")
        return v

    @model_validator(mode="after")
    def _local_unless_allowed(self):
        if not self.listen and not self.connect:
            raise ValueError("give listen and/or connect endpoints (nothing is discovered)")
        if not self.allow_remote:
            for e in self.listen + self.connect:
                if not is_loopback_endpoint(e):
                    raise ValueError(f"endpoint {e!r} leaves this host: set allow_remote = true to open it")
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user and password_file: give both (the credentials this deployment presents) or "
                             "neither")
        if self.acl_file is not None and self.users_file is None:
            raise ValueError("acl_file needs users_file: access control by user name needs authenticated users")
        if self.users_file is not None and not self.listen:
            raise ValueError("users_file needs listen endpoints: it says who may connect to this session")
        if not self.insecure:
            remote = self.remote_listeners()
            if remote and (self.users_file is None or self.acl_file is None):
                missing = " and ".join(k for k in ("users_file", "acl_file") if getattr(self, k) is None)
                raise ValueError(f"listen {remote[0]!r} leaves this host without access control: give "
                                 f"{missing} (deploy/zenoh/), or set insecure = true to run it open")
            if self.users_file is not None and self.acl_file is None:
                raise ValueError("users_file needs acl_file: without rules every authenticated user may do "
                                 "everything (give acl_file, or set insecure = true to run it so)")
        self._tls_consistent()
        return self

    def _tls_consistent(self) -> None:
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("tls_certificate and tls_private_key: give both (this host's certificate and its "
                             "key) or neither")
        if any(e.startswith("tls/") for e in self.listen) and self.tls_certificate is None:
            raise ValueError("a tls/ listen endpoint needs tls_certificate and tls_private_key (pbvic certs make)")
        if any(e.startswith("tls/") for e in self.connect) and self.tls_root_ca is None:
            raise ValueError("a tls/ connect endpoint needs tls_root_ca: the cell CA that signed the server's "
                             "certificate (else any public CA would do)")
        if self.tls_client_auth and (self.tls_root_ca is None or self.tls_certificate is None):
            raise ValueError("tls_client_auth needs tls_root_ca (to check the clients' certificates) and "
                             "tls_certificate/tls_private_key (the one this session presents)")

    def tls_extra(self) -> dict:
        """The Zenoh ``transport/link/tls`` entries of this session (empty without TLS keys); ValueError if the
        private key's file is readable by group or others (chmod 600)."""
        from pbvic.wire.zenoh_config import tls_entries

        from .secret_files import check_private_file

        if self.tls_private_key is not None:
            check_private_file(self.tls_private_key)
        return tls_entries(self.tls_root_ca, self.tls_certificate, self.tls_private_key, self.tls_client_auth)

    def remote_listeners(self) -> list[str]:
        """The listen endpoints that are not loopback (wildcards included)."""
        from pbvic.wire.zenoh_config import is_loopback

        return [e for e in self.listen if not is_loopback(e)]

    def warnings(self) -> list[str]:
        """What this session leaves open, said at every start: ``insecure`` and plain-text endpoints that
        leave the host."""
        out = []
        if self.insecure:
            what = "no access control" if self.acl_file is None else "access control"
            what += "" if self.users_file is not None else ", no authentication"
            out.append(f"zenoh.insecure = true: {what} on {', '.join(self.listen) or 'no listener'}")
        from pbvic.wire.zenoh_config import is_loopback

        plain = [e for e in self.listen + self.connect if not is_loopback(e) and not e.startswith(("tls/", "quic/"))]
        if plain:
            out.append(f"zenoh: {', '.join(plain)} leave(s) this host unencrypted (use tls/ endpoints with "
                       "tls_certificate/tls_private_key, README 'Running as a service')")
        return out


class RealtimeConfig(_Strict):
    """Real-time settings per process, applied where permitted (each refusal is logged and reported)."""

    control_priority: Priority = 0
    control_cpus: list[Annotated[int, Field(ge=0)]] | None = None
    estimation_priority: Priority = 0
    estimation_cpus: list[Annotated[int, Field(ge=0)]] | None = None
    lock_memory: bool = False
    freeze_gc: bool = True


class SimulationConfig(_Strict):
    """A simulation deployment: the scenario (a path, relative to this file) whose world the simulation
    hardware process runs in wall-clock time, serving the devices' protocols on loopback (its camera node
    sends what ``[devices.camera] payload`` asks for). A device section needs only its ``kind``: its
    addresses default to loopback (:data:`SIM_ADDRESSES`) and its ports to the free ones the cell hands over."""

    scenario: str
    rt_priority: Priority = 0


class LifecycleConfig(_Strict):
    """How ``pbvic run`` goes through the lifecycle (pbvic/runtime/service/lifecycle.py).

    ``mode = "run"`` (the default): it configures, activates and starts the task by itself and ends with
    the task, ``--duration`` or a stop. ``mode = "service"`` (the systemd unit): it brings the deployment to
    ``start`` (``unconfigured``, ``inactive`` or ``active``), the task waits for a ``start_task`` command,
    and it runs until ``stop``/SIGTERM, holding the arm between tasks."""

    mode: Literal["run", "service"] = "run"
    start: Literal["unconfigured", "inactive", "active"] | None = None
    #: after a restart the previous run did not end cleanly (systemd's Restart=), ``start = "active"`` stops
    #: at ``inactive``: the arm waits for an operator's ``activate`` unless this says otherwise
    reactivate_after_restart: bool = False
    #: the estimation process is restarted after a crash, first after ``estimation_backoff_s``, doubling each
    #: time; ``estimation_failures`` crashes within ``estimation_window_s`` end the run (a service: ``error``)
    estimation_failures: Annotated[int, Field(ge=1, le=1000)] = 5
    estimation_window_s: Annotated[float, Field(gt=0, le=86400)] = 60.0
    estimation_backoff_s: Annotated[float, Field(ge=0, le=60)] = 0.5
    #: a second estimation process in standby (imported and configured, ~150 MB) takes over after a crash
    #: within a frame or two instead of a cold start's seconds
    estimation_spare: StrictBool = True

    @model_validator(mode="after")
    def _start_for_service(self):
        if self.start is not None and self.mode != "service":
            raise ValueError("start: only for mode = 'service' (a run starts its task by itself)")
        if self.reactivate_after_restart and self.mode != "service":
            raise ValueError("reactivate_after_restart: only for mode = 'service'")
        return self

    @property
    def start_state(self) -> str:
        return self.start or ("inactive" if self.mode == "service" else "active")


_ROBOT_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


class ProcessesConfig(_Strict):
    """Where the processes run. ``estimation = "remote"``: ``pbvic run`` does not start the estimation process;
    it runs on another host (``pbvic estimate --config FILE --connect tcp/<this host>:7447``), joining the
    deployment's Zenoh router by its explicit endpoint (``[zenoh] listen`` must then be reachable from there,
    and in a secured deployment the ACL must give its identity what the stack's own processes may do). Its
    clock's offset to the robot PC's is measured over Zenoh; its estimates go out in robot time
    (pbvic/wire/timebase.py)."""

    estimation: Literal["local", "remote"] = "local"


class Deployment(StackConfig):
    robot: str = "robot"
    model: str | None = None  # MJCF or URDF of the arm (relative to this file); None: the shipped arm6.xml
    tool: ToolConfig = ToolConfig()
    camera: CameraCalibrationConfig | None = None  # a simulation takes the world's camera (with its errors)
    object: ObjectModelConfig = ObjectModelConfig()
    devices: DevicesConfig
    zenoh: ZenohConfig = ZenohConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    simulation: SimulationConfig | None = None
    lifecycle: LifecycleConfig = LifecycleConfig()
    processes: ProcessesConfig = ProcessesConfig()

    @field_validator("robot")
    @classmethod
    def _robot(cls, v):
        if not _ROBOT_NAME.fullmatch(v):
            raise ValueError("expected 1-64 letters, digits, '_' or '-' (it is a Zenoh key segment)")
        return v



_TAGGED = ("devices.arm", "devices.ft", "devices.camera")

#: per device kind, the keys that address it and their values against the simulated cell: loopback, and port 0
#: (the arm binds a free port and tells the cell; the F/T's ports are the ones the cell reports at start); the
#: cell's arm controller sends from 127.0.0.1, from a port of its own
SIM_ADDRESSES = {
    "c4g": {"host": "127.0.0.1", "port": 0, "controller_host": "127.0.0.1", "controller_port": None},
    "rsi": {"host": "127.0.0.1", "port": 0, "controller_host": "127.0.0.1", "controller_port": None},
    "netft": {"host": "127.0.0.1", "local_host": "127.0.0.1", "local_port": 0, "rdt_port": 0, "http_port": 0},
    "can_ft": {"interface": "socketcand", "channel": "can0", "host": "127.0.0.1", "port": 0},
}


def _simulation_addresses(data: dict, replace: bool) -> dict:
    """``data`` with every device address of :data:`SIM_ADDRESSES` set for the simulated cell: only where not
    given (a ``[simulation]`` deployment), or everywhere (``replace``: a robot's config dry-run with
    ``--simulate``, which must never reach a configured address)."""
    devices = data.get("devices")
    if not isinstance(devices, dict):
        return data
    out = dict(devices)
    for role, section in devices.items():
        if not isinstance(section, dict):
            continue
        addr = SIM_ADDRESSES.get(section.get("kind"), {})
        out[role] = {**section, **addr} if replace else {**addr, **section}
    return {**data, "devices": out}


def _k_e(dep: Deployment) -> float:
    return dep.estimator.environment_stiffness_N_per_m


#: the simulated cell's real-time priority in a dry run (its 1 ms / 4 ms loop and the F/T sender)
DRY_RUN_CELL_PRIORITY = 20


def _simulated_camera(data: dict) -> dict:
    """A dry run's camera: the simulated cell's camera node is a Zenoh one, so an OpenCV camera (a device on
    the robot PC, never opened in a dry run) is dry-run as the cell's Zenoh camera node sending the landmark
    points it sees (rendering 640×480 images beside the robot's real-time processes starved the renderer on
    a 2-core machine: estimates 2 s old, a safety trip)."""
    devices = data.get("devices")
    cam = devices.get("camera") if isinstance(devices, dict) else None
    if not (isinstance(cam, dict) and cam.get("kind") == "opencv"):
        return data
    zenoh = {"kind": "zenoh", "payload": "features"}
    if "lost_after_s" in cam:
        zenoh["lost_after_s"] = cam["lost_after_s"]
    return {**data, "devices": {**devices, "camera": zenoh}}


def parse_deployment(data: dict, source: str = "<deployment>", base_dir: Path | None = None,
                     simulate: str | Path | None = None, render_camera: bool = False) -> Deployment:
    """Validate ``data`` into a :class:`Deployment`; paths (model, scenario) are made absolute against
    ``base_dir`` (the config file's folder) and must exist.

    ``simulate``: a scenario file (absolute, or relative to the working directory) to dry-run this robot's
    deployment against: it becomes the ``[simulation]`` (keeping a configured ``rt_priority``) and every
    device address is replaced by the simulated cell's (:data:`SIM_ADDRESSES`); the rest is the robot's. The
    cell's own loops get ``SCHED_FIFO`` 20 where permitted (:data:`DRY_RUN_CELL_PRIORITY`), as the shipped
    simulation configs give them, unless a ``[simulation] rt_priority`` says otherwise. An OpenCV camera is
    dry-run as the cell's smart camera (:func:`_simulated_camera`) unless ``render_camera``: then the cell
    serves its rendered frames as an IP camera (MJPEG over HTTP) that the configured OpenCV grabber opens."""
    if render_camera and simulate is None:
        raise ConfigError(f"{source}: --render-camera: only with --simulate (a dry run's camera)")
    if simulate is not None:
        sim = data.get("simulation") if isinstance(data.get("simulation"), dict) else {}
        sim = {"rt_priority": DRY_RUN_CELL_PRIORITY, **sim}
        data = {**data, "simulation": {**sim, "scenario": str(Path(simulate).resolve())}}
        data = data if render_camera else _simulated_camera(data)
    if isinstance(data.get("simulation"), dict):
        data = _simulation_addresses(data, replace=simulate is not None)
    try:
        dep = Deployment.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source, tagged=_TAGGED)) from None
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    problems = []
    updates = {}
    if dep.camera is None and dep.simulation is None:
        problems.append("camera: required: the calibrated camera the estimator uses (only a [simulation] "
                        "deployment takes it from the simulated world)")
    if dep.model is not None:
        p = (base / dep.model).resolve()
        if not p.is_file():
            problems.append(f"model: file not found: {p}")
        updates["model"] = str(p)
    if dep.simulation is not None:
        p = (base / dep.simulation.scenario).resolve()
        if not p.is_file():
            problems.append(f"simulation.scenario: file not found: {p}")
        updates["simulation"] = dep.simulation.model_copy(update={"scenario": str(p)})
    z = dep.zenoh
    zu = {}
    for key in ("password_file", "users_file", "acl_file", "tls_root_ca", "tls_certificate", "tls_private_key"):
        if getattr(z, key) is not None:
            p = (base / getattr(z, key)).resolve()
            zu[key] = str(p)
            if not p.is_file():
                problems.append(f"zenoh.{key}: file not found: {p}")
    problems += _access_problems(zu)
    if zu:
        updates["zenoh"] = z.model_copy(update=zu)
    problems += _cell_problems(dep)
    ft = dep.devices.ft
    problems += stack_problems(dep, _k_e(dep), ft.range_force_N, "devices.ft.range_force_N",
                               "estimator.environment_stiffness_N_per_m", ft.range_torque_Nm,
                               "devices.ft.range_torque_Nm")
    if problems:
        raise ConfigError("\n".join(f"{source}: {p}" for p in problems))
    return dep.model_copy(update=updates)


G = 9.81  # [m/s²], for the tool's weight on the sensor


def _cell_problems(dep: Deployment) -> list[str]:
    """What a cell cannot do though each key is valid alone: CPUs this machine does not have, a principal
    point outside the image, a tool the F/T sensor cannot weigh, inverted RSI correction limits."""
    out = []
    n_cpus = os.cpu_count() or 1
    rt = dep.realtime
    cpus = [("control_cpus", rt.control_cpus)]
    if dep.processes.estimation == "local":  # a remote estimator's CPUs are another host's
        cpus.append(("estimation_cpus", rt.estimation_cpus))
    for key, ids in cpus:
        missing = sorted({c for c in ids or () if c >= n_cpus})
        if missing:
            out.append(f"realtime.{key}: CPU {', '.join(map(str, missing))} not on this machine (it has {n_cpus}: "
                       f"0..{n_cpus - 1})")
    cam = dep.camera
    if cam is not None:
        for key, size_key in (("cx", "width"), ("cy", "height")):
            v, size = getattr(cam, key), getattr(cam, size_key)
            if not 0.0 <= v < size:
                out.append(f"camera.{key}: the principal point must be inside the image (0 <= {key} < camera."
                           f"{size_key} = {size}), got {v:g}")
    ft = dep.devices.ft
    weight = dep.tool.mass_kg * G
    if weight > ft.range_force_N:
        out.append(f"tool.mass_kg: the tool weighs {weight:.1f} N ({dep.tool.mass_kg:g} kg), more than the F/T "
                   f"sensor's range (devices.ft.range_force_N = {ft.range_force_N:g} N): it saturates at rest")
    arm = dep.devices.arm
    out += _arm_source_problems(arm, dep.simulation is not None)
    if arm.kind == "rsi":
        lo, hi = arm.corr_lower_deg, arm.corr_upper_deg
        if lo >= hi:
            out.append(f"devices.arm.corr_lower_deg: must be below devices.arm.corr_upper_deg (the AXISCORR "
                       f"limits), got {lo:g} >= {hi:g}")
        elif not lo <= 0.0 <= hi:
            out.append(f"devices.arm.corr_lower_deg/corr_upper_deg: the start pose (a correction of 0°) must be "
                       f"inside the limits, got [{lo:g}, {hi:g}]")
    return out


def _arm_source_problems(arm, simulation: bool) -> list[str]:
    """An arm that would answer anyone: it listens beyond loopback (C4G Open and RSI have no authentication,
    the controller's address is the only control) and no ``controller_host`` says whom to answer. A simulated
    cell's arm is on loopback, its controller 127.0.0.1."""
    if arm.kind not in ("c4g", "rsi"):
        return []
    if arm.controller_port is not None and arm.controller_host is None:
        return ["devices.arm.controller_port: needs devices.arm.controller_host (the controller's address)"]
    if simulation or arm.controller_host is not None:
        return []
    if is_loopback_host(arm.host):
        return []
    return [f"devices.arm.controller_host: required: devices.arm.host = {arm.host!r} listens beyond loopback; "
            f"give the {arm.kind.upper()} controller's IPv4 address (datagrams from any other address are "
            f"dropped)"]


def _access_problems(paths: dict) -> list[str]:
    from .access import read_acl, read_users

    problems = []
    if "users_file" in paths and Path(paths["users_file"]).is_file():
        try:
            read_users(paths["users_file"], private=False)  # the mode: when it is used
        except ValueError as exc:
            problems.append(f"zenoh.users_file: {exc}")
    if "acl_file" in paths and Path(paths["acl_file"]).is_file():
        try:
            read_acl(paths["acl_file"])
        except ValueError as exc:
            problems.append(f"zenoh.acl_file: {exc}")
    if "password_file" in paths and Path(paths["password_file"]).is_file():
        try:
            read_password(paths["password_file"], private=False)
        except ValueError as exc:
            problems.append(f"zenoh.password_file: {exc}")
    return problems


def read_password(path: str | Path, *, private: bool = True) -> str:
    """The password in a password file: its first line, trimmed; ValueError if empty or unreadable, or
    (``private``) if group or others may read it (chmod 600, as ssh wants of a key)."""
    from .secret_files import check_private_file

    if private:
        check_private_file(path)
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    password = lines[0].strip() if lines else ""
    if not password:
        raise ValueError(f"{path}: empty (expected the password on its first line)")
    return password


def load_deployment(path: str | Path, simulate: str | Path | None = None, render_camera: bool = False) -> Deployment:
    """The deployment in ``path``; ``simulate``: dry-run against that scenario's cell, ``render_camera``: with
    its rendered frames for an OpenCV camera (see :func:`parse_deployment`)."""
    path = Path(path)
    return parse_deployment(read_toml(path, "deployment"), str(path), path.parent, simulate, render_camera)
