"""Fixed communication steps against the adaptive master: the contact force of plant.yaml and
components.yaml, written as SSP archives with the FMUs' co-simulation interface (CVODE inside
each FMU), run by Ecos (ecospy) and by a fixed-step loop over FMPy's co-simulation API, compared
with `lapcam cosim` (Radau on the FMUs' model-exchange interface). Prints a table of the largest
force difference and the wall time per communication step (docs/fmi_tools.md).

    .venv/bin/python benchmarks/cosim_comm_step.py [--systems plant components]
        [--steps 0.01 0.005 0.002 0.001] [--stop 3.0] [--engines ecos fmpy]

Both fixed-step masters exchange values once per communication step (Jacobi: every FMU steps
from the values at the start of the step). Ecos moves the values of the SSD's connections
itself; what SSP 1.0 cannot say (lapcam.pipeline.cosim.ssp: the stator's functions of time, the
force controller, the stator geometry summing several signals) is evaluated here between Ecos
steps and set with ``set_real``. The controller steps at its sample instants that fall on a
communication point (every one for steps of 10 ms and below).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lapcam.pipeline.cosim import System, run  # noqa: E402
from lapcam.pipeline.cosim.names import parse_linear  # noqa: E402
from lapcam.pipeline.cosim.ssp import (PARAMETER_SET, Signals, fmu_variables,  # noqa: E402
                                       read_document, ssd_connection)
from lapcam.pipeline.cosim.system_file import make_block, time_function  # noqa: E402
from lapcam.pipeline.stages.export_ssp import system_document, write_ssp  # noqa: E402

#: system -> contact-force signal
FORCE = {"plant": "plant.F_c", "components": "tissue.F_n"}


class FmpyEngine:
    """Every FMU as an FMPy FMU3Slave; every connection made by the loop."""

    name = "FMPy CS"
    makes_ssd_connections = False

    def __init__(self, document, step_s, stop_s, rtol):
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Slave
        self.slaves, self.refs = {}, {}
        for inst, fmu in document["fmus"].items():
            md = read_model_description(fmu)
            slave = FMU3Slave(guid=md.guid, unzipDirectory=extract(fmu),
                              modelIdentifier=md.coSimulation.modelIdentifier, instanceName=inst)
            slave.instantiate()
            slave.enterInitializationMode(tolerance=rtol, startTime=0.0, stopTime=stop_s)
            self.slaves[inst] = slave
            self.refs[inst] = {v.name: v.valueReference for v in md.modelVariables}
        self.last_set = {}

    def set(self, inst, var, value):
        self.slaves[inst].setFloat64([self.refs[inst][var]], [value])
        self.last_set[inst, var] = value

    def get(self, inst, var):
        return self.slaves[inst].getFloat64([self.refs[inst][var]])[0]

    def start(self):
        for slave in self.slaves.values():
            slave.exitInitializationMode()

    def step(self, t, h):
        for slave in self.slaves.values():
            slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)

    def close(self):
        for slave in self.slaves.values():
            slave.terminate()
            slave.freeInstance()


class EcosEngine:
    """The .ssp loaded by Ecos (its connections and parameter bindings); the loop sets the
    rest through ``set_real``.

    Ecos applies a ``set_real`` at the start of its next step, not at once: a value the loop
    sets at t = 0 would reach the FMUs only after Ecos's initialisation has computed and moved
    the outputs from the inputs' declared start values (the magnet's force from a wrong gap), a
    start transient of the loop's making. So the inputs at t = 0 (``initial``: what the same
    loop sets at t = 0 on FMPy, whose sets are immediate) are set before ``init``, which
    applies them in initialisation mode."""

    name = "Ecos"
    makes_ssd_connections = True

    def __init__(self, ssp_path, step_s, initial=None):
        from ecospy import EcosSimulation
        self.sim = EcosSimulation(step_size=step_s, ssp_path=str(ssp_path))
        self.initial = initial or {}

    def set(self, inst, var, value):
        self.sim.set_real(f"{inst}::{var}", float(value))

    def get(self, inst, var):
        return self.sim.get_real(f"{inst}::{var}")

    def start(self):
        for (inst, var), value in self.initial.items():
            self.set(inst, var, value)
        self.sim.init(parameter_set=PARAMETER_SET)   # the start values of lapcam export-ssp

    def step(self, t, h):
        self.sim.step(1)

    def close(self):
        self.sim.terminate()
        self.sim.free()


def fixed_step(document, engine, step_s, stop_s, force):
    """Run ``engine`` on the fixed grid k * step_s -> (times, contact force)."""
    variables = {i: fmu_variables(p) for i, p in document["fmus"].items()}
    signals = Signals(variables)
    inputs = {k: time_function(v, k) for k, v in (document.get("inputs") or {}).items()}
    blocks = [make_block(b, "block") for b in document.get("blocks") or []]
    held = {}
    connections, every_connection = [], []
    for source, target in document.get("connections") or []:
        every_connection.append((parse_linear(source), signals.resolve(target)))
        if engine.makes_ssd_connections and ssd_connection((source, target), signals,
                                                           variables) is not None:
            continue
        connections.append(every_connection[-1])
    direct = [(f, signals.resolve(name)) for name, f in inputs.items()
              if signals.resolve(name) is not None]

    def value(name, t):
        if name in inputs:
            return inputs[name](t)
        if name in held:
            v = held[name]
            return v(t) if callable(v) else v
        where = signals.resolve(name)
        if where is None:
            raise KeyError(name)
        return engine.get(*where)

    if not engine.makes_ssd_connections:
        for name, v in (document.get("start_values") or {}).items():
            engine.set(*signals.resolve(name), v)
    for b in blocks:
        b.reset()
    n = int(round(stop_s / step_s))
    times, forces = np.arange(n + 1) * step_s, np.full(n + 1, np.nan)
    engine.start()
    next_sample = {b.name: 0.0 for b in blocks}
    for k in range(n + 1):
        t = times[k]
        for f, where in direct:
            engine.set(*where, f(t))
        if k == 0:
            # The start: every input an FMU-to-FMU connection feeds takes its connected value
            # before the controller's first sample reads a force (an input still at its
            # declared start would give the tissue delta = 0 and the controller F_c = 0).
            for terms, where in every_connection:
                try:
                    engine.set(*where, sum(c * (1.0 if s is None else value(s, t))
                                           for c, s in terms))
                except KeyError:      # fed by a block: set after the block's first sample
                    pass
        for b in blocks:     # at the sample instants that fall on this communication point
            if t >= next_sample[b.name] - 1e-9 * step_s:
                held.update(b.step(t, {name: value(name, t) for name in b.inputs}))
                while next_sample[b.name] <= t + 1e-9 * step_s:
                    next_sample[b.name] += b.sample_time_s
        for terms, where in connections:
            engine.set(*where, sum(c * (1.0 if s is None else value(s, t)) for c, s in terms))
        forces[k] = value(force, t)
        if k < n:
            engine.step(t, step_s)
    return times, forces


def initial_inputs(document, step_s, stop_s, rtol, force):
    """{(instance, variable): value} the fixed-step loop sets at t = 0, run on FMPy up to its
    first sample and no step."""
    probe = FmpyEngine(document, step_s, stop_s, rtol)
    try:
        fixed_step(document, probe, step_s, 0.0, force)
    finally:
        probe.close()
    return probe.last_set


def compare(system, document, ssp, steps, stop_s, engines, rtol):
    force = FORCE[system]
    started = time.perf_counter()
    fine = min(steps) / 2
    reference = run(System.from_document(document, system), stop_s, output_interval_s=fine,
                    rtol=rtol, record=[force], progress=False)
    wall_ref = time.perf_counter() - started
    scale = float(np.max(np.abs(reference[force])))
    print(f"\n{system}: {force}, reference `lapcam cosim` (Radau, model exchange, rtol {rtol:g}) "
          f"{wall_ref:.1f} s wall, max |F| {scale:.4f} N")
    print("| engine | step [ms] | max abs(dF) [N] | max abs(dF) [% of max F] | within 1 % | wall [s] |")
    print("|---|---|---|---|---|---|")
    rows = []
    initial = None      # Ecos's inputs at t = 0: the same for every step size
    for engine_name in engines:
        for h in steps:
            started = time.perf_counter()
            try:
                if engine_name == "ecos":
                    if initial is None:
                        initial = initial_inputs(document, h, stop_s, rtol, force)
                    engine = EcosEngine(ssp, h, initial)
                else:
                    engine = FmpyEngine(document, h, stop_s, rtol)
                try:
                    t, f = fixed_step(document, engine, h, stop_s, force)
                finally:
                    engine.close()
                ref = np.interp(t, reference.time_s, reference[force])
                error = np.abs(f - ref)
                worst = float(np.nanmax(error)) if np.isfinite(error).all() else math.inf
                note = "yes" if worst <= 0.01 * scale else "no"
            except Exception as exc:   # a diverging exchange: an FMU refuses its inputs
                worst, note = math.inf, f"fails: {str(exc).splitlines()[0][:80]}"
            wall = time.perf_counter() - started
            label = EcosEngine.name if engine_name == "ecos" else FmpyEngine.name
            print(f"| {label} | {h * 1e3:g} | {worst:.3g} | {100 * worst / scale:.3g} | {note} "
                  f"| {wall:.1f} |", flush=True)
            rows.append({"system": system, "engine": label, "stop_time_s": stop_s,
                         "comm_step_s": h, "max_abs_dF_N": worst,
                         "max_abs_dF_pct_of_max_F": 100 * worst / scale,
                         "within_1_pct": note == "yes", "wall_s": round(wall, 1),
                         "reference_wall_s": round(wall_ref, 1), "note": note})
    return rows


def machine() -> str:
    """CPU model and core count, as docs/benchmarks.md names machines."""
    import os
    model = next((line.split(":", 1)[1].strip() for line in
                  Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), "unknown CPU")
    return f"{model}, {os.cpu_count()} cores"


#: what one row of the table measured: a newer measurement of the same replaces it
ROW_KEY = ["system", "engine", "stop_time_s", "comm_step_s"]


def write_csv(rows, path: Path, argv) -> None:
    """The table, one row per system, engine, end time and step, with the date, machine and
    command that measured it (``lapcam report --fmi-tools`` shows it). The rows of an existing
    table that this run did not measure are kept, so the table grows run by run."""
    import datetime
    import shlex

    import pandas as pd
    from lapcam.pipeline.files import atomic_write
    frame = pd.DataFrame(rows)
    frame["recorded"] = datetime.date.today().isoformat()
    frame["machine"] = machine()
    if "--csv" in argv:       # where the table went is not part of what was measured
        i = argv.index("--csv")
        argv = argv[:i] + argv[i + 2:]
    frame["command"] = "benchmarks/cosim_comm_step.py " + shlex.join(argv)
    if path.is_file():
        earlier = pd.read_csv(path)
        measured = frame.set_index(ROW_KEY).index
        earlier = earlier[~earlier.set_index(ROW_KEY).index.isin(measured)]
        frame = pd.concat([earlier, frame], ignore_index=True)
    order = {system: i for i, system in enumerate(FORCE)}
    frame = frame.sort_values(["system", "engine", "stop_time_s", "comm_step_s"],
                              key=lambda c: c.map(order) if c.name == "system" else c,
                              ascending=[True, False, True, False], kind="stable")
    atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False, float_format="%.4g"))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=["plant", "components"],
                        choices=sorted(FORCE))
    parser.add_argument("--steps", nargs="+", type=float, default=[0.01, 0.005, 0.002, 0.001])
    parser.add_argument("--stop", type=float, default=3.0, help="end time [s]")
    parser.add_argument("--engines", nargs="+", default=["ecos", "fmpy"],
                        choices=["ecos", "fmpy"])
    parser.add_argument("--rtol", type=float, default=1e-6)
    parser.add_argument("--csv", type=Path, default=None,
                        help="also write the table here (e.g. benchmarks/results/"
                             "cosim_comm_step.csv, which the report shows)")
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="lapcam-comm-step-") as tmp:
        for system in args.systems:
            yaml = ROOT / "experiments" / "systems" / f"{system}.yaml"
            ssp = write_ssp(system_document(yaml), Path(tmp) / f"{system}.ssp", system)
            document = read_document(ssp)
            rows += compare(system, document, ssp, sorted(args.steps, reverse=True), args.stop,
                            args.engines, args.rtol)
            if args.csv:     # after each system: a long run keeps what it measured
                write_csv(rows, args.csv, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
