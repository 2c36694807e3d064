"""Shared texts of the tests: the smallest valid deployment of a real cell (C4G arm, Net F/T, a video file as
camera) without its [zenoh] section, the base the configuration tests vary; and the shortened paper press the
closed-loop, session and `pbvic run` tests run."""

CELL_WITHOUT_ZENOH = """robot = "cell"
[camera]
width = 640
height = 480
fx = 579.4
fy = 579.4
cx = 319.5
cy = 239.5
position_m = [0.86, -0.92, 1.07]
rpy_deg = [-130.0, 0.0, 0.0]
[devices.arm]
kind = "c4g"
host = "127.0.0.1"
port = 0
[devices.ft]
kind = "netft"
host = "127.0.0.1"
[devices.camera]
kind = "opencv"
source = "video.mp4"
"""


def press_scenario(name: str) -> str:
    """The shortened paper task of the closed-loop tests: 3 cm above, a 3 cm press held 2 s, no retraction,
    the paper's camera calibration error."""
    return f"""name = "{name}"
seed = 11
[task]
start_height_m = 0.03
depth_m = 0.03
cruise_speed_m_per_s = 0.01
acceleration_m_per_s2 = 0.02
hold_s = 2.0
retract = false
settle_s = 0.3
[camera.calibration_error]
translation_mm = [0.0, 0.0, -12.0]
rotation_deg = [0.3, 0.0, 0.0]
focal_pct = 1.0
"""
