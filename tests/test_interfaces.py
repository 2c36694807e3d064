"""Device lifecycle of pbvic.interfaces: the order of transitions, the error state and recovery."""

import numpy as np
import pytest

from pbvic.interfaces import Arm, Clock, LifecycleError, LifecycleState
from pbvic.types import JointCommand, JointState, Status, frozen_array


class FakeClock(Clock):
    t = 0

    def now_ns(self):
        return self.t


class FakeArm(Arm):
    def __init__(self, fail_on_activate=False):
        super().__init__("fake", FakeClock())
        self.fail_on_activate = fail_on_activate
        self.calls = []
        self.t_sample = -1

    def on_configure(self):
        self.calls.append("configure")

    def on_activate(self):
        self.calls.append("activate")
        if self.fail_on_activate:
            raise ConnectionError("controller not answering")

    def on_deactivate(self):
        self.calls.append("deactivate")

    def on_close(self):
        self.calls.append("close")

    def on_error(self):
        self.calls.append("error")

    def read(self):
        return JointState(self.t_sample, 1, self.age_status(self.t_sample), frozen_array(np.zeros(6)))

    def write(self, cmd: JointCommand) -> bool:
        return self.active


def test_transitions_in_order_and_close_from_active():
    arm = FakeArm()
    with pytest.raises(LifecycleError, match="cannot go to active from unconfigured"):
        arm.activate()
    arm.configure().activate()
    assert arm.active and arm.write(JointCommand(0, np.zeros(6)))
    arm.close()
    assert arm.state is LifecycleState.FINALIZED and arm.calls == ["configure", "activate", "deactivate", "close"]
    arm.close()  # idempotent
    assert arm.calls.count("close") == 1


def test_failure_enters_error_keeps_the_reason_and_recovers():
    arm = FakeArm(fail_on_activate=True)
    arm.configure()
    with pytest.raises(ConnectionError):
        arm.activate()
    assert arm.state is LifecycleState.ERROR and "controller not answering" in arm.error
    assert arm.calls[-1] == "error"  # the safe-stop hook ran
    with pytest.raises(LifecycleError, match="error: on_activate: controller not answering"):
        arm.configure()
    arm.recover()
    assert arm.state is LifecycleState.UNCONFIGURED and arm.error is None
    with pytest.raises(LifecycleError):
        arm.recover()


def test_age_status_ok_stale_lost_error():
    arm = FakeArm()
    arm.configure().activate()
    assert arm.read().status is Status.LOST  # no sample yet
    arm.t_sample = 1_000_000
    arm.clock.t = 1_000_000 + 1_000_000
    assert arm.read().status is Status.OK
    arm.clock.t = 1_000_000 + int(arm.stale_after_s * 1e9) + 1
    assert arm.read().status is Status.STALE
    arm.fail("drive off")
    assert arm.read().status is Status.ERROR and not arm.write(JointCommand(0, np.zeros(6)))
