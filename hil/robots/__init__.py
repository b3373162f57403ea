"""The robots' HIL harnesses (one :class:`hil.engine.RobotHarness` module per robot)."""
