"""The plant as a pure stepping core (no sockets, no clock): rigid body + six rotor/motor/ESC models.

Inputs (each 1 ms step):  u_cmd (6,) propeller-acceleration commands, rad/s^2 (from the ESC bus).
Outputs:                  the plant state s (19,) and Table 3 vector x (18,); ESC telemetry
                          (rotor speed, shaft power, limit flags); the simulated time.
State:                    s, the step index k, the failure schedule, the last applied inputs.

Two plants share the interface: ``NonlinearPlant`` (the real physics, evtol.dynamics, RK4 at 1 ms)
and ``LpvPlant`` (the LPV model of eq. (4) itself, for the paper's Fig. 5 "LPV model" curve).
A non-finite command is never applied: it is counted and the previous command is held.

Starts: in steady healthy hover at ``altitude_m`` (the paper's, the default) or, with
``on_ground=True``, at rest on the landing gear (springs at their static deflection, level, rotors
stopped, commands zero). The ground plane z_N = 0 is in the physics when ``ground`` is True (the
default for a ground start; an air start has no ground unless asked, because the paper's hover runs
at altitude 0, where the gear would be underground).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from evtol.airframe import Airframe
from evtol.dynamics import (
    gear_loads,
    ground_state,
    hover_state,
    input_limit,
    pack_params,
)
from evtol.frames import ROTOR_SPEED, S_N1, X_ROTOR, all_finite, design_to_plant, plant_to_design
from evtol.lpv import LPVFamily, build_family, rho_from_speed
from evtol.messages import N_ROTORS, STEP_S, EscElectricalReport, EscTelemetry
from sitl.battery import BatteryPack
from sitl.esc import MotorFailure, available_power_W

# The compiled step, each kernel beside its numpy reference: sitl/plant_kernel.py (re-exported names).
from sitl.plant_kernel import FLAG_POWER_LIMIT, FLAG_TORQUE_LIMIT, esc_limits, specific_force_B, step_kernel  # noqa: F401

_new_object = object.__new__
_object_setattr = object.__setattr__


@dataclass(frozen=True)
class PlantConfig:
    """Initial condition and failure schedule of a run.

    ``pitch_rate_rad_s`` / ``roll_rate_rad_s``: the gust of the paper's cases (body rates at t = 0).
    ``on_ground``: start at rest on the gear (rotors stopped) instead of in hover at ``altitude_m``.
    ``ground``: put the ground plane z_N = 0 (altitude 0) into the physics; None = ``on_ground``.
    An air start with ``ground=True`` must have the gear above the ground (altitude_m > gear height).
    """

    airframe: Airframe
    dt_s: float = STEP_S
    failures: tuple[MotorFailure, ...] = ()
    pitch_rate_rad_s: float = 0.0
    roll_rate_rad_s: float = 0.0
    altitude_m: float = 0.0
    #: ESC telemetry noise (1-sigma, white, seeded): rotor speed rad/s and shaft power W.
    esc_speed_noise_rad_s: float = 0.0
    esc_power_noise_W: float = 0.0
    #: Seed of the plant's random generator (noise); same seed, same run, bit for bit.
    seed: int = 0
    on_ground: bool = False
    ground: bool | None = None
    #: Battery state of charge at the start, [0, 1]; None: the airframe's ``battery_soc_initial``.
    battery_soc: float | None = None

    def __post_init__(self) -> None:
        if self.battery_soc is not None and not (math.isfinite(self.battery_soc) and 0.0 <= self.battery_soc <= 1.0):
            raise ValueError(f"PlantConfig.battery_soc must be in [0, 1], got {self.battery_soc!r}")
        if self.esc_speed_noise_rad_s < 0 or self.esc_power_noise_W < 0:
            raise ValueError("PlantConfig noise levels must be >= 0")
        for name in ("dt_s", "pitch_rate_rad_s", "roll_rate_rad_s", "altitude_m", "esc_speed_noise_rad_s",
                     "esc_power_noise_W"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PlantConfig.{name} must be finite")
        if not 0 < self.dt_s <= 0.01:
            raise ValueError(f"PlantConfig.dt_s must be in (0, 0.01] s, got {self.dt_s}")
        if not isinstance(self.on_ground, bool) or not (self.ground is None or isinstance(self.ground, bool)):
            raise ValueError("PlantConfig.on_ground must be a bool and PlantConfig.ground a bool or None")
        if self.on_ground:
            if self.ground is False:
                raise ValueError("PlantConfig: a ground start (on_ground=True) needs ground=True or None")
            if self.altitude_m != 0.0 or self.pitch_rate_rad_s != 0.0 or self.roll_rate_rad_s != 0.0:
                raise ValueError(
                    "PlantConfig: a ground start sits on its gear; altitude_m and the initial body rates are for the "
                    "air start"
                )
        elif self.ground and self.altitude_m <= self.airframe.gear_height_m:
            raise ValueError(
                f"PlantConfig: an air start at altitude_m = {self.altitude_m:g} m with ground=True puts the gear "
                f"({self.airframe.gear_height_m:g} m below the CG) under the ground plane; start higher"
            )

    @property
    def has_ground(self) -> bool:
        """True if the ground plane z_N = 0 is in the physics."""
        return self.on_ground if self.ground is None else self.ground


@dataclass(frozen=True)
class GearLoads:
    """Landing-gear state. Arrays (4,), contact points in airframe order (FR, FL, RR, RL).

    ``penetration_m``: depth of each point below the ground plane (negative above it);
    ``normal_force_N``: the ground's normal force on it (0 without a ground or out of contact).
    """

    penetration_m: np.ndarray
    normal_force_N: np.ndarray

    @property
    def weight_on_wheels(self) -> bool:
        """True while any contact point carries load."""
        return bool(np.any(self.normal_force_N > 0.0))


@dataclass
class PlantCounters:
    steps: int = 0
    bad_commands: int = 0


@dataclass
class _Common:
    config: PlantConfig
    failures: list[MotorFailure] = field(default_factory=list)
    k: int = 0
    u_cmd: np.ndarray = field(default_factory=lambda: np.zeros(N_ROTORS))
    u_applied: np.ndarray = field(default_factory=lambda: np.zeros(N_ROTORS))
    flags: np.ndarray = field(default_factory=lambda: np.zeros(N_ROTORS, dtype=int))
    counters: PlantCounters = field(default_factory=PlantCounters)


class NonlinearPlant:
    """The nonlinear six-rotor plant of evtol.dynamics with ESC power limits and failures."""

    def __init__(self, config: PlantConfig) -> None:
        self.config = config
        self.af = config.airframe
        self.p = pack_params(self.af, ground=config.has_ground)
        self._c = _Common(config, list(config.failures))
        self.rng = np.random.default_rng(config.seed)
        if config.on_ground:
            self.s = ground_state(self.af)  # commands stay zero: rotors stopped
        else:
            self.s = hover_state(self.af, config.altitude_m)
            self.s[10] = config.roll_rate_rad_s
            self.s[11] = config.pitch_rate_rad_s
            self._c.u_cmd[:] = self.af.hover_input_rad_s2
            self._c.u_applied[:] = self.af.hover_input_rad_s2
        self._n_at_apply = self.s[ROTOR_SPEED].copy()
        # (start, end, powers): available power is constant for t in [start, end) (see _available)
        self._avail: tuple[float, float, np.ndarray] | None = None
        self._u_max_at_apply = self.input_limit()
        self._sf_for: tuple[np.ndarray, np.ndarray] | None = None  # (state, specific force) of the last step
        self._report: EscTelemetry | None = None  # the ESC report of the current step, once made
        #: The battery pack (sitl.battery), stepped with the motors' electrical power every step.
        self.battery = BatteryPack(self.af, config.battery_soc)
        self._eta = float(self.af.motor_efficiency)
        self._motor_power_W = np.zeros(N_ROTORS)  # electrical power per motor over the last step, W

    # ---- interface shared with LpvPlant ------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self._c.k * self.config.dt_s

    @property
    def k(self) -> int:
        return self._c.k

    @property
    def counters(self) -> PlantCounters:
        return self._c.counters

    def design_state(self) -> np.ndarray:
        """Table 3 vector x (18,)."""
        return plant_to_design(self.s)

    def rotor_speeds(self) -> np.ndarray:
        return self.s[ROTOR_SPEED].copy()

    def available_power_W(self) -> np.ndarray:
        """Available power per motor now, W, shape (6,) (a fresh array)."""
        return self._available().copy()

    def _available(self) -> np.ndarray:
        """Available power now (shared array, do not modify): recomputed only when the failure schedule
        can have changed it (a failure starting, a ramp running, an injection or a restore)."""
        t = self.t_s
        a = self._avail
        if a is not None and a[0] <= t < a[1]:
            return a[2]
        p = available_power_W(self.af, tuple(self._c.failures), t)
        self._avail = (t, _constant_until(self._c.failures, t), p)
        return p

    def input_limit(self) -> np.ndarray:
        """The true u_max (6,) at this instant (eq. 14 with the real remaining power)."""
        return input_limit(self.s[ROTOR_SPEED], self._available(), self.p)

    def applied(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Of the last step, at its start: rotor speeds n (6,) rad/s, the true u_max (6,) and the applied
        u (6,) rad/s^2 (the command clipped to [0, u_max], what the ESCs delivered). Fresh arrays."""
        return self._n_at_apply.copy(), self._u_max_at_apply.copy(), self._c.u_applied.copy()

    def specific_force_B(self) -> np.ndarray:
        """What an accelerometer at the CG measures now, body FRD, m/s^2 (3,), with the inputs of the
        last step applied. Kept from the step's compiled call; recomputed if ``s`` was replaced since."""
        c = self._sf_for
        if c is not None and c[0] is self.s:
            return c[1].copy()
        return specific_force_B(self.s, self._c.u_applied, self.p)

    def gear_loads(self) -> GearLoads:
        """Penetration and normal force of the four gear contact points now (see ``GearLoads``)."""
        g = gear_loads(self.s, self.p)
        return GearLoads(g[:, 0].copy(), g[:, 1].copy())

    def inject(self, failure: MotorFailure) -> None:
        """Add a failure (its at_s is absolute simulated time)."""
        self._c.failures.append(failure)
        self._avail = None

    def restore(self, motor: int) -> None:
        """Remove every failure of ``motor`` (MAV_CMD_INJECT_FAILURE type OK)."""
        self._c.failures = [f for f in self._c.failures if f.motor != motor]
        self._avail = None

    def telemetry(self) -> EscTelemetry:
        """What the six ESCs report at the current step k (``evtol.messages.EscTelemetry``): the rotor speeds
        now, and the shaft power I_p u n and limit flags of the step just taken (u the applied input, n the
        speed at that step's start), with the configured noise.

        The report of a step is made once (its noise drawn once, speeds then powers, from the plant's seeded
        generator) and returned again on later calls in the same step: the plant process and the in-process
        harness see the same report, however often they ask (a lockstep resend included).
        """
        k = self._c.k
        rep = self._report
        if rep is not None and rep.step == k:
            return rep
        n = self.s[S_N1:S_N1 + N_ROTORS].copy()
        power = self.af.rotor_spin_kg_m2 * self._c.u_applied * self._n_at_apply
        cfg = self.config
        if cfg.esc_speed_noise_rad_s > 0:
            n = n + self.rng.normal(0.0, cfg.esc_speed_noise_rad_s, N_ROTORS)
        if cfg.esc_power_noise_W > 0:
            power = power + self.rng.normal(0.0, cfg.esc_power_noise_W, N_ROTORS)
        # EscTelemetry(...) without the frozen dataclass __init__ (one object.__setattr__ per field).
        rep = _new_object(EscTelemetry)
        _object_setattr(rep, "__dict__", {"step": k, "rotor_speed_rad_s": n, "power_W": power,
                                          "flags": self._c.flags.copy()})
        self._report = rep
        return rep

    def step(self, u_cmd: np.ndarray) -> None:
        """Advance one dt with commands u_cmd (6,). Non-finite commands are refused (previous held)."""
        u_cmd = self._accept(u_cmd)
        p_avail = self._available()
        self._n_at_apply = self.s[ROTOR_SPEED].copy()
        s_new, self._u_max_at_apply, self._c.u_applied, self._c.flags, sf_B = step_kernel(
            self.s, u_cmd, p_avail, self.p, self.config.dt_s
        )
        self.s = s_new
        self._sf_for = (s_new, sf_B)
        self._draw_battery()
        self._c.k += 1
        self._c.counters.steps += 1

    def _draw_battery(self) -> None:
        """The battery delivers the six motors' electrical power over the step: shaft power I_p u n (u the
        applied input, n the speed at the step's start) divided by the motor efficiency."""
        m = self._motor_power_W
        np.multiply(self._c.u_applied, self._n_at_apply, out=m)
        m *= self.af.rotor_spin_kg_m2 / self._eta
        self.battery.step(float(m.sum()), self.config.dt_s)

    @property
    def electrical_power_W(self) -> float:
        """The six motors' electrical power over the last step, W (what the battery delivered)."""
        return float(self._motor_power_W.sum())

    def electrical(self) -> EscElectricalReport:
        """What the six ESCs report of their supply now: the pack's terminal voltage (one bus), each ESC's
        current (its electrical power over the last step / the voltage), a winding temperature that follows
        the load (25 degC + 15 degC at hover power). Shapes (6,)."""
        b = self.battery
        v = b.state().voltage_V
        cur = self._motor_power_W / v if v > 0 else np.zeros(N_ROTORS)
        temp = 25.0 + 15.0 * np.maximum(self._motor_power_W * self._eta, 0.0) / self.af.hover_power_W
        return EscElectricalReport(self._c.k, np.full(N_ROTORS, v), cur, temp)

    def _accept(self, u_cmd: np.ndarray) -> np.ndarray:
        u = np.asarray(u_cmd, dtype=float)
        if u.shape != (N_ROTORS,) or not all_finite(u):
            self._c.counters.bad_commands += 1
            return self._c.u_cmd
        self._c.u_cmd = u.copy()
        return self._c.u_cmd


def _constant_until(failures: list[MotorFailure], t_s: float) -> float:
    """End of the interval [t_s, end) over which ``available_power_W`` stays what it is at t_s."""
    end = math.inf
    for f in failures:
        if t_s < f.at_s:
            end = min(end, f.at_s)
        elif f.ramp_s > 0.0 and t_s < f.at_s + f.ramp_s:
            return t_s  # ramping: changes every step
    return end


class LpvPlant(NonlinearPlant):
    """The affine LPV model of eq. (4) used as the plant (the paper's Fig. 5 comparison).

    x(k+1) = x0(rho) + A(rho) (x(k) - x0(rho)) + B(rho) (u(k) - u0(rho)), rho from the failed
    rotor's speed (eq. 3), u the ESC-limited input. Built from the plant's own airframe.
    """

    def __init__(self, config: PlantConfig, family: LPVFamily | None = None) -> None:
        if config.has_ground:
            raise ValueError("the LPV plant is a hover model without ground contact; use the nonlinear plant")
        super().__init__(config)
        motors = {f.motor for f in config.failures}
        if len(motors) > 1:
            raise ValueError("the LPV plant models one failed motor")
        self.motor = motors.pop() if motors else 1
        self.family = family or build_family(self.af, self.motor, config.dt_s)
        self.x = plant_to_design(self.s)

    def design_state(self) -> np.ndarray:
        return self.x.copy()

    def step(self, u_cmd: np.ndarray) -> None:
        u_cmd = self._accept(u_cmd)
        n = self.x[X_ROTOR]
        self._n_at_apply = n.copy()
        p_avail = self._available()
        self._u_max_at_apply, u, self._c.flags = esc_limits(u_cmd, n, p_avail, self.p)
        self._c.u_applied = u
        rho, _ = rho_from_speed(float(n[self.motor - 1]), self.af.hover_speed_rad_s)
        m = self.family.evaluate(rho)
        self.x = m.x0 + m.A @ (self.x - m.x0) + m.B @ (u - m.u0)
        self.x[X_ROTOR] = np.maximum(self.x[X_ROTOR], 0.0)
        self.s = design_to_plant(self.x)
        self._draw_battery()
        self._c.k += 1
        self._c.counters.steps += 1
