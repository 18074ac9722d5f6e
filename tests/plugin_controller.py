"""A user controller loaded by module path in test_cli (tests/ is on sys.path)."""

from flocktwin.control import Controller


class HoldController(Controller):
    control_interval_s = 60.0

    def step(self, t_s, y):
        return {"heater": 123.0, "fan_sidewall": 17.0, "inlet": 20.0}
