"""Flying the pair: request, vehicle link (MAVSDK 4), guarded relay, safety shield, follower loop, mission.

- `request.FlyRequest` / `FlyPlan`: what to fly, every option checked; `fly.fly(request)` flies it
  (`fly.fly_vehicles` for running vehicles, `fly.fly_sitl` for the embedded simulator or ArduPilot SITL).
- `config.FlightConfig`: the [flight] table, each field with its range.
- `launch`: launch and return planning, pure world geometry (no links).
- `link.LinkHub` / `link.VehicleLink`: the only code that calls MAVSDK (telemetry cache, modes,
  arming, takeoff, parameters, shield-checked position targets).
- `relay.Relay`: passes and records every valid MAVLink frame into the flight's tlog; pins the
  vehicle's system id and address, signs and verifies (MAVLink 2 signing), counts what it refuses.
- `safety.Shield`: the only maker of `CheckedTarget`s; masks actions; `audit_tlog` replays a flight.
- `targets.send_checked`: the one way a target leaves (shield-check, send, log).
- `follower.FollowerLoop`: the follower's own >= 14 Hz loop, mirror or predictive.
- `mission.Mission`: pre-flight, takeoff, policy steps, and the safe return on every way out.
- `report`: coverage.npz and summary.json (and `run_status`: done, flying or killed).
- `run_folder.RunFolder`: the one run-folder check and lifecycle; failed log writes never stop a flight.
- `sitl`: real ArduPilot SITL instances (free instance numbers, the parameter file a bare SITL needs).
- `signing.setup_signing`: SETUP_SIGNING to a vehicle, confirmed by its signed heartbeat.
- `commands.orbit` / `commands.rtl`: one-off operations on flying vehicles.
"""
