"""slot_constructor: the per-tick samples and commands built without the dataclass __init__ are the same
objects (equal fields, frozen, slotted)."""

import dataclasses

import numpy as np
import pytest

from pbvic.types import (EMPTY, JointCommand, JointState, ObjectEstimate, Status, WrenchSample, frozen_array,
                         slot_constructor)


@pytest.mark.parametrize("cls, args", [
    (JointState, (5, 3, Status.OK, frozen_array([1.0, 2.0]), frozen_array([0.5, 0.25]))),
    (WrenchSample, (7, 1, Status.ERROR, frozen_array([1.0, 2.0, 3.0]), frozen_array([4.0, 5.0, 6.0]))),
    (JointCommand, (9, frozen_array([0.1] * 6), EMPTY)),
])
def test_same_object_as_the_dataclass_init(cls, args):
    a, b = cls(*args), slot_constructor(cls)(*args)
    assert type(b) is cls
    for f in dataclasses.fields(cls):
        assert getattr(a, f.name) is getattr(b, f.name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.t_ns = 0
    assert not hasattr(b, "__dict__")
    assert repr(a) == repr(b)


def test_default_dq_of_a_command_is_the_shared_empty_array():
    assert JointCommand(1, np.zeros(6)).dq is EMPTY


def test_refuses_classes_it_would_build_wrongly():
    with pytest.raises(TypeError):
        slot_constructor(ObjectEstimate)  # not slotted
