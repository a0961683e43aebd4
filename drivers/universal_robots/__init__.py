"""Universal Robots e-Series back end (``ur``): Dashboard, URScript and RTDE codecs and the driver.

See ``bsdf_instrument/docs/drivers_ur.md`` for the protocol subset and what is verified.
"""

from drivers.universal_robots.dashboard import (
    BANNER,
    DashboardClient,
    RobotMode,
    SafetyMode,
)
from drivers.universal_robots.driver import URRobot

__all__ = ["BANNER", "DashboardClient", "RobotMode", "SafetyMode", "URRobot"]
