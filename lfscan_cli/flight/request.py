"""What to fly, as one object that checks itself: `FlyRequest` -> `FlyPlan`.

`FlyRequest` holds what `lfscan fly` is given (vehicles or a simulator, policy or baseline, world,
config file, overrides). `validate()` checks every option and their combinations before anything is
loaded; `resolve()` loads the config tables, the policy (or baseline) and the world and returns a
`FlyPlan` (flight and safety configs, simulator overrides, inputs, run folder) - every check a flight
needs happens here, before a link opens or a vehicle arms, for the CLI and a Python caller alike.
Errors name the option as the command line spells it (`--max-steps`), or the config key for values
from the `--config` file (`flight.resend_s`).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lfscan_cli.config import field_range
from lfscan_cli.errors import ConfigError, PolicyError
from lfscan_cli.flight.config import FOLLOWER_MODES, SITL_SIM_DEFAULTS, FlightConfig
from lfscan_cli.flight.run_folder import check_out_folder
from lfscan_cli.flight.safety import SafetyConfig
from lfscan_cli.world import World

BASELINES = ("random", "lawnmower", "greedy", "plume-survey")
CONFIG_TABLES = ("flight", "safety", "sim", "env", "world", "survey")


def default_policy_dir() -> Path:
    """The shipped policy: `policies/default` next to the source tree (a checkout or editable install),
    else under the current folder."""
    import lfscan_cli

    here = Path(lfscan_cli.__file__).resolve().parent.parent / "policies" / "default"
    if here.exists():
        return here
    return Path("policies") / "default"


def default_run_dir(root: str | Path = "runs") -> Path:
    """runs/fly-YYYYmmdd-HHMMSS (with a -N suffix when taken)."""
    base = Path(root) / time.strftime("fly-%Y%m%d-%H%M%S")
    p, k = base, 1
    while p.exists():
        k += 1
        p = Path(f"{base}-{k}")
    return p


@dataclass
class FlightInputs:
    """What to fly: the world, the policy and the environment config it was trained with."""

    world: World
    env_config: Any
    policy: Any
    info: dict[str, Any] = field(default_factory=dict)
    """Recorded in summary.json (policy, world source, seed, ...)."""
    measured: Any = None
    """(X, Y, Z) bool voxels measured before this flight (`fly --continue RUN`), or None."""
    gas: Any = None
    """A GasConfig (`fly --gas PLUME.toml`): simulated beams are recorded to beams.csv while flying."""
    campaign_beams: Any = None
    """The campaign's beams so far (`fly --continue RUN`, RUN's beams.csv as gas.Beams), or None: they
    start this run's beams.csv, so that it holds the whole campaign's beams."""


def check_live_gas(env_config: Any, gas: Any, who: str) -> None:
    """PolicyError (one line, before take-off) when a gas-observing policy cannot get its features in
    flight: without `--gas` (no live sensor feed exists: a real laser's readings reach lfscan only
    afterwards, through `lfscan gas ingest`), or with gas features the flight loop does not compute."""
    from lfscan_cli.env.observation import gas_obs_size
    from lfscan_cli.gas.live import gas_feature_count

    n = gas_obs_size(env_config)
    if n == 0:
        return
    if gas is None:
        raise PolicyError(
            f"{who} observes gas ([gas] observe) and lfscan has no live gas sensor feed (a real laser's "
            "readings come in afterwards, with lfscan gas ingest): fly it with the simulated laser, --gas "
            "PLUME.toml (e.g. examples/gas/plume_fly.toml), or fly a policy that does not observe gas"
        )
    if n != gas_feature_count(env_config):
        raise PolicyError(
            f"{who} observes {n} gas features, and the flight loop computes {gas_feature_count(env_config)} "
            "(lfscan_cli/gas/live.py): it cannot fly this policy"
        )


@dataclass
class FlyRequest:
    """One `lfscan fly`: the vehicles (or a simulator), what flies them, and the overrides."""

    sitl: bool = False
    """Start simulated vehicles: the embedded simulator, or ArduPilot SITL with `sitl_binary`."""
    sitl_binary: Path | None = None
    """With `sitl`: two ArduPilot `arducopter` SITL instances from this binary."""
    leader_url: str | None = None
    """Without `sitl`: the leader's connection URL (udpin://, udpout://, tcpout://, tcpin://)."""
    follower_url: str | None = None
    """Without `sitl`: the follower's connection URL."""
    leader_sysid: int | None = None
    """The leader's MAVLink system id (None: the one autopilot heard on its link)."""
    follower_sysid: int | None = None
    """The follower's MAVLink system id."""
    policy: Path | None = None
    """Policy folder (None: the shipped policies/default, unless `baseline`)."""
    baseline: str | None = None
    """Fly a rule-based policy instead: random, lawnmower, greedy or plume-survey (needs --gas: the wind)."""
    seed: int = 0
    """World seed (generated world) and launch pick (simulators)."""
    world_file: Path | None = None
    """World .npz file instead of a generated one."""
    max_steps: int | None = None
    """Mission steps (None: the config's, default 40)."""
    out: Path | None = None
    """Run folder (None: runs/fly-YYYYmmdd-HHMMSS)."""
    force: bool = False
    """Fly into a non-empty `out` folder, replacing a previous flight's files there."""
    follower_mode: str | None = None
    """mirror or predictive (None: the config's, default predictive)."""
    response_delay_s: float | None = None
    """Embedded simulator only: motion commands act after this delay, seconds."""
    config_file: Path | None = None
    """TOML with [flight], [safety], [sim], [env], [world] (and for plume-survey [survey]) tables."""
    tables: dict[str, Any] | None = None
    """The same tables as a dict (a Python caller's alternative to `config_file`)."""
    signing_key_file: Path | None = None
    """MAVLink 2 signing key file (64 hex digits or `passphrase:...`); None: $LFSCAN_SIGNING_KEY, else none."""
    gcs_out: str | None = None
    """Copy every frame of both vehicles to a ground station at udp:HOST:PORT (read-only)."""
    no_gcs_failsafe_ok: bool = False
    """Fly real vehicles whose GCS failsafe (FS_GCS_ENABLE) is off (they would hover if lfscan died)."""
    gas_file: Path | None = None
    """A plume TOML ([gas], examples/plume.toml): record the simulated laser's beams while flying."""
    continue_run: Path | None = None
    """Campaign: an earlier run folder of the same world; start from its measured voxels and beams."""

    OPTIONS = {
        "sitl": "--sitl",
        "sitl_binary": "--sitl-binary",
        "leader_url": "--leader",
        "follower_url": "--follower",
        "leader_sysid": "--leader-sysid",
        "follower_sysid": "--follower-sysid",
        "policy": "--policy",
        "baseline": "--baseline",
        "seed": "--seed",
        "world_file": "--world",
        "max_steps": "--max-steps",
        "out": "--out",
        "force": "--force",
        "follower_mode": "--follower-mode",
        "response_delay_s": "--response-delay-s",
        "config_file": "--config",
        "signing_key_file": "--signing-key",
        "gcs_out": "--gcs-out",
        "no_gcs_failsafe_ok": "--no-gcs-failsafe-ok",
        "gas_file": "--gas",
        "continue_run": "--continue",
    }
    """The command-line option of each field (errors name these)."""

    def validate(self) -> None:
        """ConfigError (one line, naming the option) for options no flight can use; loads nothing."""
        o = self.OPTIONS
        if self.sitl and (self.leader_url or self.follower_url):
            raise ConfigError("--sitl starts its own vehicles: leave out --leader/--follower")
        if not self.sitl and (self.leader_url is None or self.follower_url is None):
            raise ConfigError("give --sitl, or both --leader URL and --follower URL")
        if self.sitl_binary is not None and not self.sitl:
            raise ConfigError("--sitl-binary goes with --sitl")
        if self.response_delay_s is not None and (not self.sitl or self.sitl_binary is not None):
            raise ConfigError("--response-delay-s applies to the embedded simulator (--sitl) only")
        if self.max_steps is not None:
            rng = field_range(FlightConfig, "max_steps")
            ms = self.max_steps
            if isinstance(ms, bool) or not isinstance(ms, int) or ms not in rng:  # type: ignore[operator]
                raise ConfigError(f"--max-steps must be a whole number in {rng}, got {ms}")
        if self.response_delay_s is not None and not (
            math.isfinite(self.response_delay_s) and 0 <= self.response_delay_s <= 60
        ):
            raise ConfigError(f"--response-delay-s must be a number in 0..60 s, got {self.response_delay_s}")
        if self.follower_mode is not None and self.follower_mode not in FOLLOWER_MODES:
            raise ConfigError(
                f"--follower-mode must be one of {', '.join(FOLLOWER_MODES)}, got {self.follower_mode!r}"
            )
        if self.baseline is not None:
            if self.policy is not None:
                raise ConfigError("give --policy or --baseline, not both")
            if self.baseline not in BASELINES:
                raise ConfigError(f"--baseline must be one of {', '.join(BASELINES)}, got {self.baseline!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"--seed must be a whole number >= 0, got {self.seed}")
        for name in ("leader_sysid", "follower_sysid"):
            sid = getattr(self, name)
            if sid is not None and not 1 <= sid <= 255:
                raise ConfigError(f"{o[name]} must be a MAVLink system id 1..255, got {sid}")
        if self.leader_sysid is not None and self.leader_sysid == self.follower_sysid:
            raise ConfigError("--leader-sysid and --follower-sysid must differ")
        if self.config_file is not None and self.tables is not None:
            raise ConfigError("give a config file or tables, not both")
        if not self.sitl:
            from lfscan_cli.flight.relay import check_urls

            check_urls(str(self.leader_url), str(self.follower_url))
        if self.sitl_binary is not None:
            b = Path(self.sitl_binary)
            if not b.is_file():
                raise ConfigError(f"--sitl-binary {b}: no such file")
            if not os.access(b, os.X_OK):
                raise ConfigError(f"--sitl-binary {b}: not executable (chmod +x it)")
        if self.out is not None:
            check_out_folder(self.out, option="--out", force=self.force)
        if self.continue_run is not None:
            c = Path(self.continue_run)
            if not c.is_dir():
                raise ConfigError(f"--continue {c}: no such run folder")
            if self.out is not None and Path(self.out).resolve() == c.resolve():
                raise ConfigError(
                    f"--continue {c} and --out are the same folder: the new sortie needs its own"
                )
        if self.gcs_out is not None:
            from lfscan_cli.flight.relay import parse_gcs_out

            parse_gcs_out(self.gcs_out)
        if self.no_gcs_failsafe_ok and self.sitl:
            raise ConfigError(
                "--no-gcs-failsafe-ok is for real vehicles: --sitl switches the GCS failsafe on"
            )

    def resolve(self) -> FlyPlan:
        """Validate, then load the config tables, policy (or baseline) and world: the plan to fly."""
        from lfscan_cli.config import from_dict, replace

        self.validate()
        doc = self._tables()
        fcfg = from_dict(FlightConfig, doc.get("flight"), where="flight")
        fcfg = replace(
            fcfg,
            {"max_steps": self.max_steps, "follower_mode": self.follower_mode, "seed": self.seed},
            where="flight",
        )
        scfg = from_dict(SafetyConfig, doc.get("safety"), where="safety")
        sim_over: dict[str, Any] = {}
        if self.sitl and self.sitl_binary is None:
            sim_over = dict(doc.get("sim") or {})
            if self.response_delay_s is not None:
                sim_over["response_delay_s"] = self.response_delay_s
            check_sim_table(sim_over)
        gas = None
        if self.gas_file is not None:
            from lfscan_cli.gas.config import load_gas_config

            gas = load_gas_config(self.gas_file)
        policy, env_cfg, pinfo = self._policy_and_env(doc, gas)
        world, winfo = self._world(env_cfg)
        if "survey" in doc:
            policy, pinfo["survey"] = self._survey_policy(doc["survey"], env_cfg, world)
        if gas is not None:
            from lfscan_cli.flight.report import gas_config_digest

            winfo["gas"] = str(self.gas_file)
            # In every summary from the first one on: a killed flight's beams still name their plume.
            winfo["gas_plume_digest"] = gas_config_digest(gas)
        run_dir = Path(self.out) if self.out is not None else default_run_dir()
        from lfscan_cli.mavlink_signing import resolve_key

        key = resolve_key(self.signing_key_file)
        inputs = FlightInputs(world, env_cfg, policy, {**pinfo, **winfo, "signed": key is not None}, gas=gas)
        if self.continue_run is not None:
            from lfscan_cli.flight.report import campaign_sortie, load_campaign_beams, load_campaign_map

            inputs.measured, record = load_campaign_map(Path(self.continue_run), world)
            inputs.campaign_beams = load_campaign_beams(Path(self.continue_run), gas)
            record["beams"] = 0 if inputs.campaign_beams is None else len(inputs.campaign_beams)
            record["plume_readings_carried"] = self._carry_readings(
                policy, env_cfg, world, inputs.campaign_beams
            )
            inputs.info["continues"] = record
            inputs.info["campaign_sortie"] = campaign_sortie(record)
        return FlyPlan(
            request=self,
            config=fcfg,
            safety=scfg,
            sim_overrides=sim_over,
            inputs=inputs,
            run_dir=run_dir,
            signing_key=key,
        )

    @staticmethod
    def _carry_readings(policy: Any, env_cfg: Any, world: World, beams: Any) -> int:
        """plume-survey continuing a campaign: where the earlier sorties' beams read the plume (excess
        over the env's background >= the policy's threshold), for its revisits. Returns how many."""
        if beams is None or not hasattr(policy, "carry_readings") or env_cfg.gas is None:
            return 0
        from lfscan_cli.gas.live import beam_excess

        excess, vox = beam_excess(beams, world, env_cfg.gas.background_ppm)
        hits = vox[excess >= policy.found_ppm_m]
        policy.carry_readings(hits)
        return int(len(hits))

    # --- loading ------------------------------------------------------------------------------

    def _tables(self) -> dict[str, Any]:
        if self.tables is not None:
            doc = dict(self.tables)
            where = "the config tables"
        elif self.config_file is not None:
            from lfscan_cli.config import load_toml

            doc = load_toml(self.config_file)
            where = str(self.config_file)
        else:
            return {}
        unknown = sorted(set(doc) - set(CONFIG_TABLES))
        if unknown:
            raise ConfigError(
                f"unknown table(s) in {where}: {', '.join(unknown)} (known: {', '.join(sorted(CONFIG_TABLES))})"
            )
        return doc

    def _policy_and_env(self, doc: dict[str, Any], gas: Any = None) -> tuple[Any, Any, dict[str, Any]]:
        """The policy (or baseline), the env config it flies with, and its summary record. `gas`: the
        flight's `--gas` GasConfig: a baseline's env config without a plume gets it (a wind-aware
        baseline reads the wind the operator is told from it), a gas-observing policy needs it."""
        import dataclasses

        from lfscan_cli.env.config import EnvConfig, env_config_from_toml

        if self.baseline is not None:
            from lfscan_cli.rl.policy import make_baseline

            env_cfg = env_config_from_toml(doc) if ("env" in doc or "world" in doc) else EnvConfig()
            if gas is not None and env_cfg.gas is None:
                # plume-survey reads the wind and each decision's last beam excess from the gas
                # features: it observes them, live from this flight's beams.
                g = dataclasses.replace(gas, observe=True) if self.baseline == "plume-survey" else gas
                env_cfg = dataclasses.replace(env_cfg, gas=g)
            if self.baseline == "plume-survey" and env_cfg.gas is None:
                raise ConfigError(
                    "--baseline plume-survey flies downwind of the release and needs the wind: give --gas "
                    "PLUME.toml (its [gas.wind] is what the operator's met station reads)"
                )
            check_live_gas(env_cfg, gas, f"--baseline {self.baseline}")
            return (
                make_baseline(self.baseline, env_cfg, self.seed),
                env_cfg,
                {"policy": f"baseline:{self.baseline}"},
            )
        from lfscan_cli.rl.policy import load_policy

        path = Path(self.policy) if self.policy is not None else default_policy_dir()
        if not path.exists():
            raise PolicyError(
                f"no policy at {path}"
                + (" (the shipped default)" if self.policy is None else "")
                + f"; pass --policy DIR or --baseline NAME ({', '.join(BASELINES)})"
            )
        try:
            pol = load_policy(path)
        except PolicyError as e:
            if self.policy is not None:
                raise
            raise PolicyError(
                f"the shipped policy cannot be used ({e}); pass --policy DIR or --baseline NAME"
            ) from None
        check_live_gas(pol.env_config, gas, f"the policy at {path}")
        conflicts = env_conflicts(doc, pol.env_config)
        if conflicts:
            raise ConfigError(
                f"the policy at {path} flies with the environment it was trained with, but the --config file "
                f"sets {'; '.join(conflicts[:3])}{' ...' if len(conflicts) > 3 else ''}: remove these from "
                "[env]/[world] (use --world FILE for another map)"
            )
        return pol, pol.env_config, {"policy": str(path)}

    def _survey_policy(self, table: Any, env_cfg: Any, world: World) -> tuple[Any, dict[str, Any]]:
        """--baseline plume-survey with the --config file's [survey] table (release area, planes:
        rl/survey_config.py), the area placed in `world`; the table as flown, for summary.json."""
        if self.baseline != "plume-survey":
            raise ConfigError(
                "the --config file's [survey] table sets up --baseline plume-survey; this flight flies "
                f"{'--baseline ' + self.baseline if self.baseline else 'a policy'}: remove [survey] or fly "
                "--baseline plume-survey"
            )
        from lfscan_cli.config import to_dict
        from lfscan_cli.rl.baselines import make_baseline
        from lfscan_cli.rl.survey_config import load_survey_config

        survey = load_survey_config(table).in_world(world)
        return make_baseline("plume-survey", env_cfg, self.seed, survey=survey), to_dict(survey)

    def _world(self, env_cfg: Any) -> tuple[World, dict[str, Any]]:
        from lfscan_cli.world import generate_world, load_world

        if self.world_file is not None:
            w = load_world(self.world_file)
            return w, {"world": str(self.world_file), "world_digest": w.digest()}
        w = generate_world(env_cfg.world, self.seed)
        return w, {
            "world": f"generated seed {self.seed}",
            "world_seed": self.seed,
            "world_digest": w.digest(),
        }


@dataclass
class FlyPlan:
    """A resolved `FlyRequest`: everything `fly()` needs, all checked."""

    request: FlyRequest
    config: FlightConfig
    safety: SafetyConfig
    sim_overrides: dict[str, Any]
    """[sim] table and --response-delay-s for the embedded simulator."""
    inputs: FlightInputs
    run_dir: Path
    signing_key: bytes | None = None
    """The MAVLink 2 signing key (from --signing-key or $LFSCAN_SIGNING_KEY), or None."""

    def describe(self) -> str:
        """One sentence for the confirmation prompt before real vehicles arm."""
        r = self.request
        return (
            f"Fly the pair at {r.leader_url} (leader) and {r.follower_url} (follower)? Both will arm, take off "
            f"and follow {self.inputs.info.get('policy')} for up to {self.config.max_steps} steps"
        )


def env_conflicts(doc: dict[str, Any], env_cfg: Any) -> list[str]:
    """Keys the file's [env]/[world] tables set to values other than the policy's (unknown keys raise)."""
    if "env" not in doc and "world" not in doc:
        return []
    from lfscan_cli.config import to_dict
    from lfscan_cli.env.config import env_config_from_toml

    env_config_from_toml(doc)  # unknown keys and bad values are errors, as without a policy
    table = dict(doc.get("env") or {})
    if "world" in doc:
        table["world"] = doc["world"]
    out: list[str] = []

    def walk(given: dict[str, Any], actual: dict[str, Any], prefix: str) -> None:
        for k, v in given.items():
            a = actual.get(k)
            if isinstance(v, dict) and isinstance(a, dict):
                walk(v, a, f"{prefix}{k}.")
                continue
            same = a == v or (isinstance(a, list) and isinstance(v, list | tuple) and list(v) == a)
            if isinstance(a, int | float) and isinstance(v, int | float) and not isinstance(v, bool):
                same = float(a) == float(v)
            if not same:
                out.append(f"{prefix}{k} = {v!r} (policy: {a!r})")

    walk(table, to_dict(env_cfg), "env.")
    return out


def check_sim_table(table: dict[str, Any]) -> None:
    """The embedded simulator's settings (fly's defaults + `table`), checked as the simulator will."""
    from lfscan_cli.config import from_dict
    from lfscan_cli.sim.config import SimConfig

    from_dict(SimConfig, {**SITL_SIM_DEFAULTS, **table}, where="sim").validate()
