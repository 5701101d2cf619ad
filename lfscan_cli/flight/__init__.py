"""Flying the pair: vehicle link (MAVSDK 4), recording relay, safety shield, follower loop, mission.

- `link.LinkHub` / `link.VehicleLink`: the only code that calls MAVSDK (telemetry cache, modes,
  arming, takeoff, parameters, shield-checked position targets).
- `relay.Relay`: forwards and records every MAVLink frame into the flight's tlog.
- `safety.Shield`: the only maker of `CheckedTarget`s; masks actions; `audit_tlog` replays a flight.
- `follower.FollowerLoop`: the follower's own >= 14 Hz loop, mirror or predictive.
- `mission.Mission`: pre-flight, takeoff, policy steps, and the safe return on every way out.
- `fly.fly` / `fly.fly_sitl`: run folder, links, embedded simulator or ArduPilot SITL, mission.
- `commands.orbit` / `commands.rtl`: one-off operations on flying vehicles.
"""
