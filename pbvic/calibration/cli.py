"""``pbvic calibrate intrinsics | extrinsics | ft``: run a calibration, record its inputs, report, and write
the deployment section it determines (a diff; ``--write`` updates the file, ``--output PATH`` writes a new one).

* ``intrinsics IMAGES… --board SPEC`` → ``[camera]`` width, height, fx, fy, cx, cy, distortion;
* ``extrinsics --config DEPLOY --board SPEC`` → the whole ``[camera]`` section: the intrinsics it used
  (``--intrinsics`` RESULT, else the config's own) and the camera's pose ``position_m``, ``rpy_deg``;
* ``ft --config DEPLOY`` → ``[tool]`` mass_kg and com_m (the bias is reported: the run tares it at start).

The extrinsics and F/T commands drive the deployment's cell through a pose set (``--poses FILE``, or the
simulated cell's own) or recompute from a recording (``--from-recording DIR``).
"""

from __future__ import annotations

import datetime as _dt
import sys
import tomllib
from pathlib import Path

import numpy as np

from . import CalibrationError

__all__ = ["add_parser", "solve_extrinsics", "solve_ft", "read_poses"]


def add_parser(sub) -> None:
    c = sub.add_parser("calibrate", help="calibrate a cell: camera intrinsics, camera pose, F/T bias and tool load",
                       description=__doc__.split("\n\n")[0])
    cs = c.add_subparsers(dest="what", required=True)

    def outputs(p, config_required: bool):
        p.add_argument("--config", required=config_required, metavar="DEPLOY.toml",
                       help="the deployment file whose section the result updates (shown as a diff)")
        g = p.add_mutually_exclusive_group()
        g.add_argument("--write", action="store_true", help="update --config in place (after showing the diff)")
        g.add_argument("--output", metavar="PATH", help="write the updated deployment to a new file")
        p.add_argument("--record", metavar="DIR",
                       help="folder for the recorded inputs (default: calibration/KIND-TIME)")
        p.add_argument("--from-recording", metavar="DIR", help="recompute from a recording instead of new inputs")

    i = cs.add_parser("intrinsics", help="camera matrix and distortion from images of a board")
    i.add_argument("images", nargs="*", metavar="IMAGE", help="images of the board (any format OpenCV reads)")
    i.add_argument("--board", metavar="SPEC", help="e.g. checkerboard:10x7:30 or charuco:8x6:40:30:DICT_5X5_100")
    i.add_argument("--distortion", choices=("none", "standard", "full"), default="standard",
                   help="lens model: none, standard = k1 k2 p1 p2 (default), full = k1 k2 p1 p2 k3")
    outputs(i, False)
    i.set_defaults(func=_intrinsics)

    e = cs.add_parser("extrinsics", help="the fixed camera's pose in the robot base, from a board the robot carries")
    e.add_argument("--board", metavar="SPEC", help="the board on the robot (its orientation must be unique)")
    e.add_argument("--intrinsics", metavar="RESULT", help="result.json of `pbvic calibrate intrinsics` (or its "
                   "recording folder); default: the config's [camera]")
    e.add_argument("--poses", metavar="FILE", help="TOML with q_deg = [[6 joint angles], …] to visit; "
                   "default: the simulated cell's own set")
    outputs(e, True)
    e.set_defaults(func=_extrinsics)

    f = cs.add_parser("ft", help="F/T bias, tool mass and centre of gravity from static poses")
    f.add_argument("--poses", metavar="FILE", help="TOML with q_deg = [[6 joint angles], …] to visit; "
                   "default: the simulated cell's own set")
    f.add_argument("--samples", type=int, default=500, help="F/T samples averaged per pose (default 500)")
    outputs(f, True)
    f.set_defaults(func=_ft)


# --- helpers ---------------------------------------------------------------------------------------------------
def _stamp(kind: str, rec_path) -> str:
    return f"written by pbvic calibrate {kind} on {_dt.date.today().isoformat()} from {rec_path}"


def _say(msg: str) -> None:
    print(msg, file=sys.stderr)


def _finish(args, section: str, values: dict, kind: str, rec_path) -> None:
    from .config_edit import apply_section, section_text

    if args.config is None:
        print(f"\n{section_text(section, values)}")
        _say("not written: give --config DEPLOY.toml to see it as a diff of a deployment file")
        return
    diff, written = apply_section(Path(args.config), section, values, write=args.write,
                                  output=Path(args.output) if args.output else None, comment=_stamp(kind, rec_path))
    print("\n" + (diff or f"{args.config}: [{section}] already holds these values"))
    if written is not None:
        _say(f"wrote {written}")
    elif diff:
        _say(f"not written: --write updates {args.config}, --output PATH writes a new file")


def _load_deployment(path):
    from pbvic.config.deployment import load_deployment

    return load_deployment(path)


def read_poses(path) -> list[np.ndarray]:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"--poses {path}: not readable TOML ({exc})") from None
    q = data.get("q_deg")
    try:
        a = np.radians(np.asarray(q, dtype=float))
    except (TypeError, ValueError):
        a = None
    if a is None or a.ndim != 2 or a.shape[1] != 6 or not np.all(np.isfinite(a)):
        raise CalibrationError(f"--poses {path}: expected q_deg = [[6 joint angles in degrees], …]")
    return list(a)


def _kinematics(dep):
    from pbvic.kinematics import Kinematics

    try:
        return Kinematics(dep.model)
    except ValueError as exc:
        raise CalibrationError(f"the deployment's kinematic model: {exc}") from None


def _camera_keys_from(obj, where: str) -> dict:
    keys = ("width", "height", "fx", "fy", "cx", "cy", "distortion")
    try:
        d = {k: obj[k] for k in keys}
        d["width"], d["height"] = int(d["width"]), int(d["height"])
        for k in ("fx", "fy", "cx", "cy"):
            d[k] = float(d[k])
        d["distortion"] = [float(v) for v in d["distortion"]]
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{where}: expected the intrinsics {', '.join(keys)}") from None
    if len(d["distortion"]) != 5 or not all(np.isfinite([d["fx"], d["fy"], d["cx"], d["cy"], *d["distortion"]])) \
            or d["fx"] <= 0 or d["fy"] <= 0:
        raise CalibrationError(f"{where}: expected positive focal lengths, a finite centre and 5 distortion "
                               "coefficients")
    return d


def _intrinsics_keys(args, dep, recorded: dict | None) -> tuple[dict, str]:
    """The intrinsics the extrinsics use, and where they came from."""
    import json

    if args.intrinsics:
        p = Path(args.intrinsics)
        p = p / "result.json" if p.is_dir() else p
        try:
            data = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"--intrinsics {args.intrinsics}: not a readable result.json ({exc})") from None
        from .intrinsics import IntrinsicsResult

        return IntrinsicsResult.from_dict(data).camera_keys(), str(p)
    if recorded is not None:
        return _camera_keys_from(recorded, "the recording's camera"), "the recording"
    if dep.camera is not None:
        return _camera_keys_from(dep.camera.model_dump(), f"{args.config} [camera]"), f"{args.config} [camera]"
    raise CalibrationError("the extrinsics need the camera's intrinsics: give --intrinsics RESULT (from `pbvic "
                           "calibrate intrinsics`) or a [camera] section in the config")


# --- intrinsics ------------------------------------------------------------------------------------------------
def _intrinsics(args) -> int:
    from .board import parse_board
    from .intrinsics import calibrate_intrinsics
    from .recording import Recording, default_recording_dir, load_image_file

    if args.from_recording:
        if args.images or args.board:
            raise CalibrationError("--from-recording takes the images and the board from the recording: give neither")
        rec = Recording.open(args.from_recording, "intrinsics")
        board = parse_board(rec.field("board", str))
        distortion = rec.manifest.get("distortion", "standard")
        images = [(Path(p).stem, rec.load_image(p)) for p in rec.field("images", list)]
    else:
        if not args.board:
            raise CalibrationError("give --board SPEC (e.g. checkerboard:10x7:30): the board the images show")
        board = parse_board(args.board)
        if not args.images:
            raise CalibrationError("no images given: pass the images of the board")
        distortion = args.distortion
        images = [(Path(p).stem, load_image_file(p)) for p in args.images]
        rec = Recording.create(args.record or default_recording_dir("intrinsics"), "intrinsics", board=board.spec,
                               distortion=distortion, sources=[str(Path(p).resolve()) for p in args.images])
        rec.manifest["images"] = [rec.add_image(f"{k:03d}_{name}", img) for k, (name, img) in enumerate(images)]
        rec.save()
        _say(f"recorded the inputs in {rec.path}")
    dep_text_camera = _config_camera(args.config)
    result = calibrate_intrinsics(images, board, distortion)
    if not args.from_recording:
        rec.write_result(result.to_dict())
    print(result.report())
    if args.config is not None and dep_text_camera is None:
        # a [camera] needs the pose too: the extrinsics write the whole section from this result
        hint = (f"{args.config} has no [camera] section yet, and the intrinsics alone would leave it incomplete "
                f"(position_m, rpy_deg): run `pbvic calibrate extrinsics --config {args.config} --intrinsics "
                f"{rec.path / 'result.json'}`, which writes the whole section")
        if args.write or args.output:
            raise CalibrationError(hint)
        from .config_edit import section_text

        print(f"\n{section_text('camera', result.camera_keys())}")
        _say(f"not written: {hint}")
        return 0
    _finish(args, "camera", result.camera_keys(), "intrinsics", rec.path)
    if dep_text_camera and "position_m" in dep_text_camera:
        _say("note: the camera's pose (position_m, rpy_deg) was calibrated with the previous intrinsics: "
             "run `pbvic calibrate extrinsics` again")
    return 0


def _config_camera(config) -> dict | None:
    """The raw [camera] table of a deployment file (validated when the section is written)."""
    if config is None:
        return None
    try:
        return tomllib.loads(Path(config).read_text()).get("camera")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"--config {config}: not readable TOML ({exc})") from None


# --- extrinsics ------------------------------------------------------------------------------------------------
def _extrinsics(args) -> int:
    from .board import parse_board
    from .recording import Recording

    dep = _load_deployment(args.config)
    if args.from_recording:
        if args.board or args.poses:
            raise CalibrationError("--from-recording takes the board and the poses from the recording: give neither")
        rec = Recording.open(args.from_recording, "extrinsics")
        board = parse_board(rec.field("board", str))
    else:
        if not args.board:
            raise CalibrationError("give --board SPEC: the board the robot carries (e.g. checkerboard:10x7:30)")
        board = parse_board(args.board)
    if not board.orientation_unique:
        raise CalibrationError(
            f"{board.describe()} looks the same turned by 180°, so the views cannot agree on where it sits on the "
            "robot: use a checkerboard with an even and an odd number of squares (e.g. 10x7) or a ChArUco board")
    cam_keys, cam_from = _intrinsics_keys(args, dep, rec.manifest.get("camera") if args.from_recording else None)
    if not args.from_recording:
        rec = _capture_extrinsics(args, dep, board, cam_keys)
    result = solve_extrinsics(rec, dep, board, cam_keys, cam_from)
    if not args.from_recording:
        rec.write_result({**result.to_dict(), "intrinsics": cam_keys, "intrinsics_from": cam_from})
    print(f"intrinsics from {cam_from}")
    print(result.report())
    _finish(args, "camera", {**cam_keys, **result.camera_keys()}, "extrinsics", rec.path)
    return 0


def _capture_extrinsics(args, dep, board, cam_keys):
    """Drive the cell through the pose set, recording an image and the joint positions at each pose (the
    manifest is saved after every pose, so an interrupted run leaves a usable recording)."""
    from .cell import open_cell
    from .recording import Recording, default_recording_dir

    cell = open_cell(dep, board)
    try:
        poses = read_poses(args.poses) if args.poses else cell.default_poses("extrinsics")
        rec = Recording.create(args.record or default_recording_dir("extrinsics"), "extrinsics", board=board.spec,
                               gripper_frame="flange", camera=cam_keys, config=str(Path(args.config).resolve()),
                               views=[])
        for k, q in enumerate(poses):
            cell.move_to(q)
            name = f"pose_{k:03d}"
            rec.manifest["views"].append({"name": name, "image": rec.add_image(name, cell.image()),
                                          "q": cell.joint_positions().tolist()})
            rec.save()
            _say(f"  {name}: captured")
    finally:
        cell.close()
    _say(f"recorded the inputs in {rec.path}")
    return rec


def solve_extrinsics(rec, dep, board, cam_keys, cam_from):
    from .handeye import solve_eye_to_hand
    from .intrinsics import detect_views

    kin = None
    names, B, images = [], [], []
    for k, v in enumerate(rec.field("views", list)):
        where = f"views[{k}]"
        if not isinstance(v, dict) or "image" not in v or ("q" not in v and "base_T_gripper" not in v):
            raise CalibrationError(f"{rec.path / 'manifest.json'}: {where}: expected image and q (or base_T_gripper)")
        names.append(str(v.get("name", f"view_{k:03d}")))
        if "q" in v:
            kin = kin or _kinematics(dep)
            p, R = kin.frame_pose(rec.matrix(v["q"], (kin.nq,), f"{where}.q"), "flange")
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, p
        else:
            T = rec.matrix(v["base_T_gripper"], (4, 4), f"{where}.base_T_gripper")
        B.append(T)
        images.append((names[-1], rec.load_image(v["image"])))
    if len(set(names)) != len(names):
        raise CalibrationError(f"{rec.path / 'manifest.json'}: the views' names must be unique")
    found, _, size = detect_views(images, board)
    if size != (cam_keys["width"], cam_keys["height"]):
        raise CalibrationError(f"the images are {size[0]}×{size[1]} px, but the intrinsics ({cam_from}) are for "
                               f"{cam_keys['width']}×{cam_keys['height']}")
    by_name = dict(found)
    K = np.array([[cam_keys["fx"], 0.0, cam_keys["cx"]], [0.0, cam_keys["fy"], cam_keys["cy"]], [0.0, 0.0, 1.0]])
    return solve_eye_to_hand(B, [by_name.get(n) for n in names], K, np.array(cam_keys["distortion"]), board.spec,
                             "flange", names)


# --- F/T -----------------------------------------------------------------------------------------------------
def _ft(args) -> int:
    from .recording import Recording

    dep = _load_deployment(args.config)
    if args.from_recording:
        if args.poses:
            raise CalibrationError("--from-recording takes the poses from the recording: do not give --poses")
        rec = Recording.open(args.from_recording, "ft")
    else:
        if args.samples < 10:
            raise CalibrationError(f"--samples {args.samples}: average at least 10 samples per pose")
        rec = _capture_ft(args, dep)
    result = solve_ft(rec, dep)
    if not args.from_recording:
        rec.write_result(result.to_dict())
    print(result.report())
    _finish(args, "tool", result.tool_keys(), "ft", rec.path)
    return 0


def _capture_ft(args, dep):
    """Drive the cell through the pose set, recording the joint positions and the F/T samples at rest."""
    from .cell import open_cell
    from .recording import Recording, default_recording_dir
    from .toolload import GRAVITY

    cell = open_cell(dep)
    try:
        poses = read_poses(args.poses) if args.poses else cell.default_poses("ft")
        rec = Recording.create(args.record or default_recording_dir("ft"), "ft", sensor_frame="ft_site",
                               gravity=list(GRAVITY), samples="samples.npz", config=str(Path(args.config).resolve()))
        entries, forces, torques = [], [], []
        for k, q in enumerate(poses):
            cell.move_to(q)
            f, t = cell.wrench_samples(args.samples)
            entries.append({"name": f"pose_{k:03d}", "q": cell.joint_positions().tolist()})
            forces.append(f)
            torques.append(t)
            _say(f"  pose_{k:03d}: {args.samples} samples")
    finally:
        cell.close()
    rec.manifest["poses"] = entries
    rec.save_arrays("samples.npz", force=np.array(forces), torque=np.array(torques))
    rec.save()
    _say(f"recorded the inputs in {rec.path}")
    return rec


def solve_ft(rec, dep):
    from .toolload import GRAVITY, solve_tool_load

    poses_in = rec.field("poses", list)
    arrays = rec.load_arrays(str(rec.field("samples", str)), "force", "torque")
    F, T = arrays["force"], arrays["torque"]
    if F.ndim != 3 or F.shape[0] != len(poses_in) or F.shape[2] != 3 or T.shape != F.shape:
        raise CalibrationError(f"{rec.path}: samples: expected force and torque of shape ({len(poses_in)}, N, 3)")
    kin = None
    names, Rs = [], []
    for k, pe in enumerate(poses_in):
        where = f"poses[{k}]"
        if not isinstance(pe, dict) or ("q" not in pe and "R_base_sensor" not in pe):
            raise CalibrationError(f"{rec.path / 'manifest.json'}: {where}: expected q or R_base_sensor")
        names.append(str(pe.get("name", f"pose_{k:03d}")))
        if "q" in pe:
            kin = kin or _kinematics(dep)
            _, R = kin.frame_pose(rec.matrix(pe["q"], (kin.nq,), f"{where}.q"), "ft_site")
        else:
            R = rec.matrix(pe["R_base_sensor"], (3, 3), f"{where}.R_base_sensor")
        Rs.append(R)
    valid = np.isfinite(F).all(axis=2) & np.isfinite(T).all(axis=2)
    empty = [names[k] for k in range(len(names)) if not valid[k].any()]
    if empty:
        raise CalibrationError(f"no valid F/T sample at {', '.join(empty)} (saturated or lost): record these poses "
                               "again")
    f_mean = np.array([F[k][valid[k]].mean(axis=0) for k in range(len(names))])
    t_mean = np.array([T[k][valid[k]].mean(axis=0) for k in range(len(names))])
    gravity = rec.matrix(rec.manifest.get("gravity", list(GRAVITY)), (3,), "gravity")
    return solve_tool_load(np.array(Rs), f_mean, t_mean, gravity=gravity, names=names)
