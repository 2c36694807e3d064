"""The smallest valid deployment of a real cell (C4G arm, Net F/T, a video file as camera), without its
[zenoh] section: the base the configuration tests vary."""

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
