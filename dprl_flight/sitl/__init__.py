"""dprl-sitl: a simulated multirotor behind a MAVLink endpoint, to fly dprl-fly without hardware.

It is a vehicle, not part of the flight bridge, in four parts: `rules` holds what differs between the autopilots it
imitates (ArduCopter, PX4), `vehicle` is the simulated vehicle (its state machine, control and physics), `server` is
its MAVLink server (the link, receiving, commands, setpoints, parameters, stream scheduling, the real-time loop) and
`telemetry` builds the messages it streams. `SitlVehicle` starts its own `MavlinkServer`.
"""

from dprl_flight.sitl.rules import RULES, ArduCopterRules, AutopilotRules, PX4Rules
from dprl_flight.sitl.server import MavlinkServer
from dprl_flight.sitl.vehicle import HOME_LAT, HOME_LON, SitlState, SitlVehicle

__all__ = ["RULES", "ArduCopterRules", "AutopilotRules", "PX4Rules", "HOME_LAT", "HOME_LON", "MavlinkServer",
           "SitlState", "SitlVehicle"]
