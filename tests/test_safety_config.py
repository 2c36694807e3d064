"""The [safety] section: typed, validated, its defaults the library's, bad values named (scenario and
deployment), the limits checked against the press and the sensor's ranges."""

import math

import numpy as np
import pytest

from pbvic.config import ConfigError, parse_scenario
from pbvic.config.deployment import parse_deployment
from pbvic.control.safety import SafetyParams
from pbvic.estimation.health import HealthParams
from pbvic.shapes import SHIPPED_TOOL
from pbvic.runtime.stack.builder import build_control_session, build_supervisor, build_controller


def test_the_defaults_are_the_librarys():
    sf, S, H = parse_scenario({}).safety, SafetyParams(), HealthParams()
    assert sf.params(S.dt) == S
    assert sf.health_params() == H
    assert (sf.force_limit_N, sf.moment_limit_Nm, sf.force_action) == (S.force_limit, S.moment_limit, S.force_action)
    assert sf.estimator_position_std_max_mm == pytest.approx(1e3 * H.position_std_max)
    assert sf.estimator_orientation_std_max_deg == pytest.approx(math.degrees(H.orientation_std_max))


def test_keys_reach_the_supervisor_and_the_health():
    s = parse_scenario({"safety": {"force_limit_N": 90, "force_action": "hold", "joint_velocity_limit_rad_per_s":
                                   [1, 1, 1, 2, 2, 2], "landmark_loss_s": 0.5, "estimator_nis_max": 4}})
    P = s.safety.params(0.001)
    assert P.force_limit == 90.0 and P.force_action == "hold" and P.joint_velocity_limit == [1, 1, 1, 2, 2, 2]
    H = s.safety.health_params()
    assert H.landmark_loss_time == 0.5 and H.nis_max == 4.0
    sup = build_supervisor(s, build_controller(s, SHIPPED_TOOL, (0.0, 0.0, 0.0)))
    assert sup._vmax == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0] and sup.params.force_limit == 90.0


@pytest.mark.parametrize("safety, key, expected", [
    ({"force_limit_N": -1}, "safety.force_limit_N", "greater than 0"),
    ({"force_limit_N": 130}, "safety.force_limit_N", "below the F/T sensor's range (ft.range_force_N = 130 N)"),
    ({"force_limit_N": 60}, "safety.force_limit_N", "the press asks for 50 N, more than 80%"),
    ({"moment_limit_Nm": 10}, "safety.moment_limit_Nm", "torque range (ft.range_torque_Nm = 10 N·m)"),
    ({"force_action": "flee"}, "safety.force_action", "'retract' or 'hold'"),
    ({"limit_action": "ignore"}, "safety.limit_action", "'clamp' or 'hold'"),
    ({"stale_action": "ride"}, "safety.stale_action", "'hold' or 'retract'"),
    ({"estimator_action": "panic"}, "safety.estimator_action", "'ride', 'hold' or 'retract'"),
    ({"retract_distance_m": 0}, "safety.retract_distance_m", "greater than 0"),
    ({"retract_speed_m_per_s": float("inf")}, "safety.retract_speed_m_per_s", "finite"),
    ({"joint_velocity_limit_rad_per_s": [1, 2, 3]}, "safety.joint_velocity_limit_rad_per_s", "6 of them"),
    ({"joint_acceleration_limit_rad_per_s2": 0}, "safety.joint_acceleration_limit_rad_per_s2", "positive number"),
    ({"joint_margin_rad": -0.1}, "safety.joint_margin_rad", "greater than or equal to 0"),
    ({"command_step_limit_rad": "big"}, "safety.command_step_limit_rad", "valid number"),
    ({"ft_max_age_s": 0}, "safety.ft_max_age_s", "greater than 0"),
    ({"estimator_rejected_max": 1.5}, "safety.estimator_rejected_max", "less than or equal to 1"),
    ({"landmark_loss_s": -1}, "safety.landmark_loss_s", "greater than 0"),
    ({"gain_ramp_s": -1}, "safety.gain_ramp_s", "greater than or equal to 0"),
    ({"force_limt_N": 100}, "safety.force_limt_N", "unknown key"),
])
def test_bad_values_name_the_key(safety, key, expected):
    with pytest.raises(ConfigError) as info:
        parse_scenario({"safety": safety}, "s.toml")
    msg = str(info.value)
    assert f"s.toml: {key}" in msg and expected in msg, msg


def test_a_small_sensor_needs_its_own_limits():
    with pytest.raises(ConfigError) as info:
        parse_scenario({"ft": {"range_force_N": 100, "range_torque_Nm": 5}}, "s.toml")
    msg = str(info.value)
    assert "safety.force_limit_N: must be below the F/T sensor's range (ft.range_force_N = 100 N)" in msg
    assert "safety.moment_limit_Nm: must be below the F/T sensor's torque range (ft.range_torque_Nm = 5 N·m)" in msg
    parse_scenario({"ft": {"range_force_N": 100, "range_torque_Nm": 5},
                    "safety": {"force_limit_N": 90, "moment_limit_Nm": 4}})


DEPLOYMENT = {
    "devices": {"arm": {"kind": "sim"}, "ft": {"kind": "sim"}, "camera": {"kind": "sim"}},
    "camera": {"width": 640, "height": 480, "fx": 580, "fy": 580, "cx": 320, "cy": 240,
               "position_m": [0.86, -0.9, 1.1], "rpy_deg": [-130, 0, 0]},
}


def test_a_deployment_checks_the_limits_against_its_sensor():
    assert parse_deployment(DEPLOYMENT).safety.force_limit_N == SafetyParams().force_limit
    data = {**DEPLOYMENT, "devices": {**DEPLOYMENT["devices"], "ft": {"kind": "sim", "range_torque_Nm": 6}}}
    with pytest.raises(ConfigError) as info:
        parse_deployment(data, "robot.toml")
    assert ("robot.toml: safety.moment_limit_Nm: must be below the F/T sensor's torque range "
            "(devices.ft.range_torque_Nm = 6 N·m)") in str(info.value)
    data["safety"] = {"moment_limit_Nm": 5, "force_limit_N": 200}
    with pytest.raises(ConfigError, match=r"robot.toml: safety.force_limit_N: .*devices.ft.range_force_N = 130 N"):
        parse_deployment(data, "robot.toml")


def test_the_control_task_is_built_with_its_supervisor():
    from pbvic.shapes import object_shape
    from pbvic.runtime.stack.cell import Cell

    cell = Cell(SHIPPED_TOOL, object_shape("plane"), None, 0.04, np.eye(3), (0.0, 0.0, 0.0))
    task = build_control_session(cell, parse_scenario({}), link=None, clock=lambda: 0)
    assert task.supervisor is not None and task.supervisor.params == SafetyParams()
    assert task.sub_steps == 1
