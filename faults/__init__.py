"""The fault model shared by the simulators and the HIL harness (below both: it imports neither).

- :mod:`faults.plans`: fault windows and plans (what is injected, when, with which parameters);
- :mod:`faults.clock`: the one plan clock (the scenario's start as t = 0) and device-fault edges;
- :mod:`faults.catalogue`: the named faults a matrix cell can ask for, per robot, with what each does.
"""

from faults.clock import DeviceFaultSchedule, PlanClock
from faults.plans import (
    DEVICE_FAULTS,
    FAULT_KINDS,
    HOST_FAULTS,
    LINK_FAULTS,
    NO_FAULT,
    FaultPlan,
    FaultWindow,
)

__all__ = ["DEVICE_FAULTS", "FAULT_KINDS", "HOST_FAULTS", "LINK_FAULTS", "NO_FAULT", "DeviceFaultSchedule",
           "FaultPlan", "FaultWindow", "PlanClock"]
