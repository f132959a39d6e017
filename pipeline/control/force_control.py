"""The discrete-time force controller, safety layer, sensor, arm and plan blocks (docs/models.md 2.5-2.6).

Everything here is a ``DiscreteBlock`` of the co-simulation master (``lapcam.pipeline.cosim``):
``name``, ``sample_time_s``, ``inputs`` (signals read: FMU variables such as ``plant.F_c`` or
other blocks' outputs), ``outputs`` (``"<block>.<signal>"``, held between steps), ``reset()``
and ``step(t_s, inputs) -> {output: value}``. SI units throughout.

Control law (:class:`PidLaw`, the law the design stage analyses). With the force excess
``e_k = F_meas,k - F_ref`` [N] (the plant's gain dF_c/dD is negative, so a positive error
opens the gap), a PID in velocity (incremental) form::

    v_k  = Kp e_k + I_k + Dd_k
    I_k  = I_{k-1} + Ki Ts e_{k-1}                                  (forward Euler)
    Dd_k = (Tf Dd_{k-1} + Kd (e_k - e_{k-1})) / (Tf + Ts)          (filtered derivative)
    u_k  = sat_[u_lo, u_hi]( u_{k-1} + clip(s_k (v_k - v_{k-1}), +-rate Ts) )

In z: ``u = s C(z) e`` with ``C(z) = Kp + Ki Ts/(z - 1) + Kd (z - 1)/((Tf + Ts) z - Tf)``.
The velocity form is its own anti-windup: the held command ``u_{k-1}`` is the saturated one,
so range and rate limits never wind anything up. The gain schedule ``s_k = k_m(h_ref) /
k_m(h_k)`` divides by the magnetic stiffness ``k_m = -dF_my/dh`` at the measured distance h
(the plant's gain is nearly k_m: docs/models.md 2.6), which keeps the loop gain the same from 0.5
to 6 N. In velocity form the schedule multiplies increments only, so at an equilibrium (e = 0)
the linearised loop is exactly ``s C(z)`` with s frozen.

Safety layer (:class:`SafetyLayer`), applied to every command, in this order of priority:
  1. range: D in [D_min, D_max] = [0, 60] mm, always;
  2. fall prevention: the pull predicted by the magnet model at the measured h, moved by the
     commanded change of D (``h' = h + D_cmd - D_now``), must stay >= m g + F_min: D is bounded
     from above by ``D_now + h_fall - h_meas - margin`` with ``F_my(h_fall) = m g + F_min``;
  3. damage prevention: D is bounded from below so that the force predicted at the measured
     h stays <= F_max, and so that the force predicted from the wall part ``w = h - D``
     (filtered, moved by its closing rate over the loop's lag ``damage_lead_s``) stays <=
     ``F_max - DAMAGE_MARGIN_N`` (the damage cap: it holds whatever the set point);
     if the contact force (measured, or estimated) exceeds F_max the gap opens at the arm's
     full rate, overriding the controller (and the controller's held command follows);
  4. sensor fallback: a force reading that is NaN, stale (older than ``stale_after_s``) or
     outside the sensor's physical range [-tol, full scale) is replaced by the estimate from the
     Hall-sensor distance, ``F_c ~= F_my(h) - m g`` (exact at rest), low-pass filtered, and the
     block outputs ``force_fallback = 1``;
  5. lateral decoupling: ``|x_s - x| > decoupling_offset_m`` or the offset beyond
     ``decoupling_peak_fraction`` of the offset of peak lateral pull at the current h (beyond
     that peak the lateral pull falls as the capsule lags: it is left behind) raises
     ``decoupled = 1`` (latched) and the motion-plan block stops.
"""

from __future__ import annotations

import math

from lapcam.models.errors import ParameterError
from lapcam.models.magnet_statics import MagnetModel
from lapcam.pipeline.control.arguments import positive
from lapcam.pipeline.control.arm import Arm, MotionPlan
from lapcam.pipeline.control.controller_file import read_controller_file
from lapcam.pipeline.control.law import PidGains, PidLaw
from lapcam.pipeline.control.safety import SafetyConfig, SafetyLayer
from lapcam.pipeline.control.sensors import HallSensor

#: Contact force [N] that the damage cap keeps below F_max: what its lead does not cover when
#: a wall starts to close at 20 mm/s with the arm at rest, plus the filtered Hall noise
#: (docs/models.md 2.6, "The damage limit holds whatever the controller file says").
DAMAGE_MARGIN_N = 0.6


class ForceController:
    """The force controller with its safety layer as one block (module docstring).

    Gains, set point, limits and schedule come from ``design`` (``results/controller/
    controller.json``) unless given. Inputs: the force sensor's reading and sample time, the
    Hall distance, the arm's position D, the stator's and capsule's lateral positions.
    Outputs (``<name>.``): ``D_cmd`` [m] (applied ``computation_delay_samples`` later),
    ``F_used`` [N], ``fallback``, ``fall_limited``, ``damage_limited``, ``backoff``,
    ``decoupled`` (0/1 flags).
    """

    FLAGS = ("fallback", "fall_limited", "damage_limited", "backoff", "decoupled")

    def __init__(self, name: str = "controller", design: str | dict | None = None,
                 sample_time_s: float | None = None, set_point_N: float | None = None,
                 kp_m_per_N: float | None = None, ki_m_per_Ns: float | None = None,
                 kd_m_s_per_N: float = 0.0, derivative_filter_s: float = 0.02,
                 h_ref_m: float | None = None, computation_delay_samples: int | None = None,
                 D0_m: float = 0.010, schedule_limits=(0.2, 5.0),
                 force_input: str = "force_sensor.F_c",
                 force_time_input: str = "force_sensor.t_sample", hall_input: str = "hall.h",
                 arm_input: str = "arm.D", x_s_input: str | None = "plan.x_s",
                 x_input: str | None = "plant.x", safety: dict | None = None,
                 magnet: MagnetModel | None = None):
        doc = read_controller_file(design) if design else {}
        ctl = doc.get("controller", {})
        lim = doc.get("limits", {})

        def pick(value, key, where=ctl):
            if value is not None:
                return value
            if key not in where:
                raise ParameterError(f"ForceController: {key} is needed (give it, or a design "
                                     f"file that has it)")
            return where[key]

        Ts = float(pick(sample_time_s, "sample_time_s"))
        self.gains = PidGains(float(pick(kp_m_per_N, "kp_m_per_N")),
                              float(pick(ki_m_per_Ns, "ki_m_per_Ns")),
                              float(ctl.get("kd_m_s_per_N", kd_m_s_per_N)),
                              float(ctl.get("derivative_filter_s", derivative_filter_s)), Ts)
        self.set_point_N = float(pick(set_point_N, "set_point_N", doc if design else {}))
        delay = pick(computation_delay_samples, "computation_delay_samples")
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) \
                or not math.isfinite(delay) or not float(delay).is_integer() or delay < 0:
            raise ParameterError(f"ForceController: computation_delay_samples must be a whole "
                                 f"number >= 0, got {delay!r}")
        self.delay = int(delay)
        sched = ctl.get("gain_schedule", {})
        self.h_ref_m = float(h_ref_m if h_ref_m is not None else sched.get("h_ref_m", 0.051))
        safety_kw = {k: lim[k] for k in ("F_min_N", "F_max_N", "D_min_m", "D_max_m") if k in lim}
        if "arm_rate_limit_m_per_s" in lim:
            safety_kw["rate_limit_m_per_s"] = lim["arm_rate_limit_m_per_s"]
        loop = doc.get("loop", {})
        # the damage cap leads the wall by the time until the arm has followed a reading: the
        # Hall filter and the rate filter, a sample, the computation delay and the arm's lag
        # 2 zeta / w_n
        arm_wn = 2.0 * math.pi * float(loop.get("arm_natural_frequency_Hz", 4.0))
        arm_lag_s = 2.0 * float(loop.get("arm_damping", 0.8)) / arm_wn
        filter_s = float((safety or {}).get("fallback_filter_s",
                                            SafetyConfig.fallback_filter_s))
        safety_kw["damage_lead_s"] = 2.0 * filter_s + (self.delay + 1) * Ts + arm_lag_s
        safety_kw["damage_margin_N"] = DAMAGE_MARGIN_N
        safety_kw.update(safety or {})
        self.safety = SafetyLayer(SafetyConfig(**safety_kw), magnet)
        c = self.safety.config
        if not (math.isfinite(self.set_point_N) and c.F_min_N <= self.set_point_N <= c.F_max_N):
            raise ParameterError(f"ForceController: set_point_N {self.set_point_N:g} N is outside "
                                 f"the force band [F_min_N, F_max_N] = [{c.F_min_N:g}, "
                                 f"{c.F_max_N:g}] N; expected a set point inside the band")
        if not c.D_min_m <= D0_m <= c.D_max_m:
            raise ParameterError(f"ForceController: D0_m {D0_m} outside [{c.D_min_m}, "
                                 f"{c.D_max_m}]")
        self.D0_m = float(D0_m)
        self.schedule_limits = tuple(float(v) for v in schedule_limits)
        self.k_ref = self.safety.magnet.stiffness_N_per_m(self.h_ref_m)
        self.name, self.sample_time_s = name, Ts
        ins = [force_input, force_time_input, hall_input, arm_input]
        if x_s_input and x_input:
            ins += [x_s_input, x_input]
        self.inputs = tuple(ins)
        self.outputs = tuple(f"{name}.{s}" for s in ("D_cmd", "F_used") + self.FLAGS)
        self.units = {o: "1" for o in self.outputs}
        self.units[f"{name}.D_cmd"], self.units[f"{name}.F_used"] = "m", "N"
        self.law = PidLaw(self.gains, self.D0_m, c.rate_limit_m_per_s)
        self.reset()

    def reset(self):
        self.law.reset()
        self._h_f = math.nan
        self._w_f = math.nan              # the wall part h - D of the distance, filtered
        self._w_rate = 0.0                # its rate [m/s], filtered
        self._t_prev = None
        self._queue = [self.D0_m] * self.delay
        self._decoupled = False

    def step(self, t_s, inputs):
        F, t_F, h, D_now = (float(inputs[n]) for n in self.inputs[:4])
        first = self._t_prev is None
        dt = self.sample_time_s if first else t_s - self._t_prev
        self._t_prev = t_s
        if math.isfinite(h):
            a = dt / (self.safety.config.fallback_filter_s + dt)
            self._h_f = h if not math.isfinite(self._h_f) else self._h_f + a * (h - self._h_f)
            if not first:          # the first reading precedes the first command
                self._update_wall(h - D_now, a, dt)
        h_use = self._h_f
        valid = self.safety.force_valid(F, t_s - t_F)
        if valid:
            F_used = F
        elif math.isfinite(h_use):
            F_used = self.safety.hall_force_N(h_use)
        else:
            F_used = math.nan
        lo_s, hi_s = self.schedule_limits
        s = 1.0
        if math.isfinite(h_use):
            s = min(max(self.k_ref / self.safety.magnet.stiffness_N_per_m(h_use), lo_s), hi_s)
        prev = self.law.u_prev
        if math.isfinite(F_used):
            request = self.law.update(F_used - self.set_point_N, s,
                                      self.safety.config.D_min_m, self.safety.config.D_max_m)
        else:                    # nothing to go on: hold the last command
            request = prev
        decision = self.safety.limit(request, prev, D_now, h_use,
                                     F_used if math.isfinite(F_used) else 0.0, not valid,
                                     self.sample_time_s, self.damage_distance_m(D_now))
        self.law.track(decision.D_cmd_m)
        if len(self.inputs) == 6:
            x_s, x = float(inputs[self.inputs[4]]), float(inputs[self.inputs[5]])
            if self.safety.decoupled(x_s, x, h_use):
                self._decoupled = True
        if self._queue:
            out_cmd = self._queue[0]
            self._queue = self._queue[1:] + [decision.D_cmd_m]
        else:
            out_cmd = decision.D_cmd_m
        n = self.name
        return {f"{n}.D_cmd": out_cmd, f"{n}.F_used": F_used,
                f"{n}.fallback": float(decision.fallback),
                f"{n}.fall_limited": float(decision.fall_limited),
                f"{n}.damage_limited": float(decision.damage_limited),
                f"{n}.backoff": float(decision.backoff),
                f"{n}.decoupled": float(self._decoupled)}

    def _update_wall(self, w_m: float, a: float, dt: float) -> None:
        """Filter the wall part ``w = h - D`` of the measured distance (the arm's own D is
        known exactly, so filtering w instead of h puts no lag on the arm's motion) and its
        rate (a second filter of the same time constant on the filtered value's increments)."""
        if not math.isfinite(self._w_f):
            self._w_f = w_m
            return
        w_new = self._w_f + a * (w_m - self._w_f)
        if dt > 0:
            self._w_rate += a * ((w_new - self._w_f) / dt - self._w_rate)
        self._w_f = w_new

    def damage_distance_m(self, D_now_m: float) -> float:
        """The distance the damage cap predicts at the arm's position ``D_now_m``: the
        filtered wall part, moved by its closing rate over ``damage_lead_s`` (a wall that
        closes in is met where it will be once the arm has followed; one that opens is not
        counted), NaN without a Hall reading yet."""
        lead = self.safety.config.damage_lead_s
        return D_now_m + self._w_f + min(self._w_rate, 0.0) * lead


class ForceControlLoop:
    """Hall sensor, force controller with safety layer, arm and motion plan as ONE block.

    The co-simulation master orders blocks by what they read at the same instant, through the
    FMUs' direct feedthrough, and rejects cycles. Here every path is a cycle: the Hall distance
    ``plant.h = H + D + e_s + e_r - delta`` depends directly on the arm's D, the controller
    reads the Hall distance and the arm reads the controller, and the plan reads the
    controller's decoupling flag while the controller reads the plan's x_s. Physically there is
    no loop (the arm's position and the plan's output are states: they depend on past
    commands only), so this block runs the four at their own rates inside, on a base tick:
    at each tick, in this order, the plan (with the flag of the last controller step), the Hall
    sensor, the controller (with the arm's current D) and the arm (integrating the command it
    held over the last tick, then taking the new one). A sub-block is due when ``t`` reaches its
    next sample instant (instants quantised to the tick: the Hall's 7 ms become ticks).

    Keyword groups are passed to the parts: ``hall``, ``controller``, ``arm``, ``plan`` (dicts
    of their constructor arguments; the names and the signals between them are set here).
    Outputs: the controller's, ``<name>.h_meas``, ``<name>.D``, ``<name>.D_rate``,
    ``<name>.x_s``, ``<name>.psi_s``. With ``continuous_motion`` (default) ``<name>.D``,
    ``<name>.D_rate``, ``<name>.x_s`` and ``<name>.psi_s`` are trajectories until the next
    tick (:meth:`Arm.trajectory`, :meth:`MotionPlan.trajectory`; the master evaluates them at
    every solver stage), so the plant sees the arm and the stator move continuously, as they
    do; without, they are held from tick to tick (D and x_s jump at every tick, and the stiff
    solver resolves a contact transient after each jump: ~5x the steps).
    """

    def __init__(self, name: str = "loop", tick_s: float = 0.001, hall: dict | None = None,
                 controller: dict | None = None, arm: dict | None = None,
                 plan: dict | None = None, force_input: str = "force_sensor.F_c",
                 force_time_input: str = "force_sensor.t_sample",
                 distance_input: str = "plant.h", x_input: str = "plant.x",
                 hold_gap: bool = False, continuous_motion: bool = True):
        self.name = name
        if not isinstance(continuous_motion, bool):
            raise ParameterError(f"ForceControlLoop: continuous_motion must be true or false, "
                                 f"got {continuous_motion!r}")
        self.continuous_motion = continuous_motion
        self.sample_time_s = positive("ForceControlLoop", "tick_s", tick_s)
        n = name
        self.hall = HallSensor(name=f"{n}_hall", distance_input=distance_input, **(hall or {}))
        ctl = dict(controller or {})
        D0 = ctl.get("D0_m", 0.010)
        self.controller = ForceController(
            name=n, force_input=force_input, force_time_input=force_time_input,
            hall_input=f"{n}_hall.h", arm_input=f"{n}_arm.D", x_s_input=f"{n}_plan.x_s",
            x_input=x_input, **ctl)
        arm_kw = dict(arm or {})
        arm_kw.setdefault("D0_m", D0)
        self.arm = Arm(name=f"{n}_arm", command_input=f"{n}.D_cmd", **arm_kw)
        self.plan = MotionPlan(name=f"{n}_plan", stop_input=f"{n}.decoupled", **(plan or {}))
        self.hold_gap = bool(hold_gap)      # open loop: D held at D0, no interlock, no plan stop
        self.inputs = (force_input, force_time_input, distance_input, x_input)
        self.outputs = self.controller.outputs + tuple(
            f"{n}.{s}" for s in ("h_meas", "D", "D_rate", "x_s", "psi_s"))
        self.units = dict(self.controller.units)
        self.units.update({f"{n}.h_meas": "m", f"{n}.D": "m", f"{n}.D_rate": "m/s",
                           f"{n}.x_s": "m", f"{n}.psi_s": "rad"})
        self.reset()

    def reset(self):
        for b in (self.hall, self.controller, self.arm, self.plan):
            b.reset()
        self._due = {b.name: 0.0 for b in (self.hall, self.controller, self.plan)}
        self._sig = {f"{self.name}.decoupled": 0.0, f"{self.name}.D_cmd": self.arm.D0}
        self._ctl_out = {o: 0.0 for o in self.controller.outputs}
        self._ctl_out[f"{self.name}.D_cmd"] = self.arm.D0
        self._ctl_out[f"{self.name}.F_used"] = math.nan

    def _is_due(self, block, t):
        if t + 1e-9 * self.sample_time_s >= self._due[block.name]:
            while self._due[block.name] <= t + 1e-9 * self.sample_time_s:
                self._due[block.name] += block.sample_time_s
            return True
        return False

    def step(self, t_s, inputs):
        sig = self._sig
        sig.update(inputs)
        if self._is_due(self.plan, t_s):
            plan_in = {f"{self.name}.decoupled": 0.0} if self.hold_gap else sig
            sig.update(self.plan.step(t_s, plan_in))
        if self._is_due(self.hall, t_s):
            sig.update(self.hall.step(t_s, sig))
        sig[f"{self.name}_arm.D"] = self.arm.D
        if self._is_due(self.controller, t_s):
            self._ctl_out = self.controller.step(t_s, sig)
            if self.hold_gap:
                self._ctl_out[f"{self.name}.D_cmd"] = self.arm.D0
            sig.update(self._ctl_out)
        sig.update(self.arm.step(t_s, sig))
        n = self.name
        out = dict(self._ctl_out)
        out.update({f"{n}.h_meas": sig.get(f"{n}_hall.h", math.nan),
                    f"{n}.D": sig[f"{n}_arm.D"], f"{n}.D_rate": sig[f"{n}_arm.D_rate"],
                    f"{n}.x_s": sig[f"{n}_plan.x_s"], f"{n}.psi_s": sig[f"{n}_plan.psi_s"]})
        if self.continuous_motion:
            out[f"{n}.D"], out[f"{n}.D_rate"] = self.arm.trajectory()
            out[f"{n}.x_s"], out[f"{n}.psi_s"] = self.plan.trajectory()
        return out

