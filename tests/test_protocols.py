"""The typed interfaces (controller/protocols.py) hold for every built-in controller and plant."""

from __future__ import annotations

import numpy as np
import pytest

from controller.delay import DelayCompensated
from controller.errors import InputError
from controller.plan import Decision
from controller.protocols import Controller, Plant, check_controller
from controller.registry import build_controller
from controller.scenario import BUILTINS, builtin
from plant.nonlinear import NonlinearPlant
from plant.simulation import make_plant

NAMES = sorted(BUILTINS)


@pytest.fixture(scope="module")
def controllers() -> dict:
    return {name: build_controller(builtin(name)) for name in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_every_builtin_controller_is_a_controller(name, controllers):
    ctrl = controllers[name]
    assert isinstance(ctrl, Controller)
    expected = "x-block" if name.startswith("ch2") or name == "periodic-h2" else None  # chapter 3 has no reading of (2.13h)
    assert ctrl.terminal_reading == expected


@pytest.mark.parametrize("name", NAMES)
def test_every_builtin_plant_is_a_plant(name):
    assert isinstance(make_plant(builtin(name)), Plant)


@pytest.mark.parametrize("name", NAMES)
def test_a_plain_controller_refuses_inputs_ahead(name, controllers):
    scn = builtin(name)
    with pytest.raises(InputError, match="compensate"):
        controllers[name].step(1, scn.x0, np.zeros((1, scn.m)))


def test_a_plain_controller_accepts_empty_inputs_ahead_and_decides_as_without(controllers):
    scn = builtin("ch2-event")
    ctrl = controllers["ch2-event"]
    with_empty = ctrl.step(0, scn.x0, np.zeros((0, scn.m))).plan
    without = ctrl.step(0, scn.x0).plan
    assert np.array_equal(with_empty.inputs, without.inputs) and np.array_equal(with_empty.lam, without.lam)


def test_the_delay_wrapper_keeps_the_controller_signature(controllers):
    scn = builtin("ch2-event")
    wrapped = DelayCompensated(controllers["ch2-event"], scn.A, scn.B, 1)
    assert isinstance(wrapped, Controller) and wrapped.terminal_reading == "x-block"
    assert isinstance(wrapped.step(0, scn.x0), Decision)


@pytest.mark.parametrize("name", ["ch3-self", "ch3-nonlinear-self"])
def test_after_reset_a_controller_answers_as_a_fresh_one(name):
    """Route: the first answer of a freshly built controller, against the same object's answer
    after other decisions (which leave warm starts) and reset()."""
    scn = builtin(name)
    ctrl = build_controller(scn)
    fresh = ctrl.step(0, scn.x0).plan
    ctrl.step(1, 0.5 * scn.x0)
    ctrl.reset()
    again = ctrl.step(0, scn.x0).plan
    assert np.array_equal(again.inputs, fresh.inputs) and again.horizon == fresh.horizon


def test_check_controller_names_what_a_factory_object_lacks():
    class OnlyStep:
        def step(self, t, x, u_ahead=None):
            raise AssertionError

    with pytest.raises(InputError, match="lacks terminal_reading, reset"):
        check_controller(OnlyStep(), "--controller-factory x:y")
    ctrl = build_controller(builtin("ch3-self"))
    assert check_controller(ctrl, "ch3-self") is ctrl


def _ca_plant(x0, seed):
    return NonlinearPlant(builtin("ch3-nonlinear-self").model, np.asarray(x0, float), "uniform", seed=seed)


def test_the_plants_transition_draws_the_next_parameters_like_step():
    """Route: a second plant of the same seed stepped from the same state."""
    a, b = _ca_plant([0.1, -0.2], 3), _ca_plant([0.1, -0.2], 3)
    u, w = np.array([0.4]), np.array([0.01, 0.0])
    x1 = a.step(u, w)
    assert np.array_equal(b.transition(b.x0, u, w), x1)
    assert np.array_equal(a.parameter_history, b.parameter_history)


def test_reset_with_a_seed_restarts_the_parameter_stream_of_that_seed():
    """Route: a plant constructed with that seed."""
    p = _ca_plant(np.zeros(2), 0)
    p.step(np.zeros(1), np.zeros(2))
    x0 = p.reset(seed=7)
    q = _ca_plant(np.zeros(2), 7)
    for _ in range(5):
        p.step(np.zeros(1), np.zeros(2))
        q.step(np.zeros(1), np.zeros(2))
    assert np.array_equal(x0, np.zeros(2)) and np.array_equal(p.parameter_history, q.parameter_history)


def test_the_layers_of_a_wrapped_controller_are_read_off_the_wrapper_protocol(controllers):
    """The guard finds itself inside a delay compensation through ``Wrapper.layers`` (issue 32,
    the house: it used ``getattr(ctrl, "inner", None)``). Route: the layers built here by hand,
    outermost first; an object that merely has an attribute named ``inner`` is not a wrapper."""
    from controller.guard import GuardedController, controller_class, guard_of
    from controller.protocols import Wrapper

    scn = builtin("ch2-event")
    plain = controllers["ch2-event"]
    guard = GuardedController(plain, scn.n, scn.m)
    outer = DelayCompensated(guard, scn.A, scn.B, 1)
    assert list(Wrapper.layers(outer)) == [outer, guard, plain]
    assert list(Wrapper.layers(None)) == []
    assert guard_of(outer) is guard and guard_of(guard) is guard and guard_of(plain) is None
    assert controller_class(guard) == type(plain).__name__ and controller_class(outer) == "DelayCompensated"

    class NotAWrapper:
        inner = guard

    obj = NotAWrapper()
    assert list(Wrapper.layers(obj)) == [obj] and guard_of(obj) is None
