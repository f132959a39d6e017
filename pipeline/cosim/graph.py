"""The signal graph of a :class:`~lapcam.pipeline.cosim.system.System`: every signal gets a
slot (an index into one float array), every driven FMU input its sources (a linear
combination of slots and constants), and every slot the slots that must be computed before
it within one evaluation (an FMU output after the inputs it depends on by the FMU's
``ModelStructure``: direct feedthrough). A cycle in that graph is an algebraic loop; the
blocks step in the graph's dependency order.

Names are resolved strictly: a new (external) signal may not be named like an FMU variable
(``plant.HH`` beside ``plant.H``) and must be read by a connection or a block; every start
value names a settable FMU variable inside its declared range; every signal of a connection
source carries the unit of the FMU input it drives (an empty unit is not compared). Each is
an error with the close matches, so a misspelling never leaves an input at its default."""

from __future__ import annotations

import math
from typing import Callable

from lapcam.models.errors import ParameterError, unknown_name
from lapcam.pipeline.cosim.fmu import FmuInstance
from lapcam.pipeline.cosim.names import parse_linear


class SignalGraph:
    """Slots, connections and dependencies of a system's signals.

    ``slot_of``/``slot_names``: signal name <-> slot; ``drive``: driven FMU input (instance,
    variable) -> [(coefficient, source slot or None for a constant)]; ``external``: (slot,
    function of time) of the external inputs (an FMU input driven by one gets its own slot
    ``__external__:<name>``); ``target_slots``: driven input -> its slot; ``blocks``: the
    blocks in the order they step."""

    def __init__(self, system, fmus: dict[str, FmuInstance]):
        self.system, self.fmus = system, fmus
        self.slot_of: dict[str, int] = {}
        self.slot_names: list[str] = []
        self._add_blocks()
        self.drive: dict[tuple[str, str], list[tuple[float, int | None]]] = {}
        self.external: list[tuple[int, Callable]] = []
        targets_seen = self._add_external_inputs()
        self._add_connections(targets_seen)
        self._check_external_signals_are_read()
        self._check_start_values()
        # every FMU variable that has a slot and is not a driven input is read from its FMU
        target_slots = {}
        for (inst, var) in self.drive:
            target_slots[(inst, var)] = self._slot_for_var(inst, var)
        self.target_slots = target_slots
        # block inputs must resolve
        for b in system.blocks:
            for name in b.inputs:
                try:
                    self.slot(name)
                except ParameterError as exc:
                    raise ParameterError(f"block {b.name!r} input: {exc}") from None
        self._order_blocks()

    # -- names ----------------------------------------------------------------------------
    def fmu_variable(self, name: str):
        """(instance, variable name) of an FMU signal, or None."""
        owners = [i for i, f in self.fmus.items() if name in f.variables]
        if len(owners) == 1:
            return owners[0], name
        if len(owners) > 1:
            raise ParameterError(f"signal {name!r} is a variable of FMU instances "
                                 f"{owners}; write it as '<instance>.{name}'")
        head, _, rest = name.partition(".")
        if head in self.fmus and rest in self.fmus[head].variables:
            return head, rest
        return None

    def known_names(self) -> list[str]:
        names = [n for f in self.fmus.values() for n in f.variables if n != "time"]
        names += [o for b in self.system.blocks for o in b.outputs]
        names += list(self.system.inputs)
        return names

    def slot(self, name: str, *, create_external: bool = False) -> int:
        if name in self.slot_of:
            return self.slot_of[name]
        if create_external or self.fmu_variable(name) is not None:
            return self.new_slot(name)
        raise ParameterError(unknown_name("signal", name, self.known_names()))

    def new_slot(self, name: str) -> int:
        self.slot_of[name] = len(self.slot_names)
        self.slot_names.append(name)
        return self.slot_of[name]

    # -- building ----------------------------------------------------------------------------
    def _add_blocks(self) -> None:
        """A slot per block output, after checking the block's interface and names."""
        system = self.system
        names = set()
        for b in system.blocks:
            for attr in ("name", "sample_time_s", "inputs", "outputs", "reset", "step"):
                if not hasattr(b, attr):
                    raise ParameterError(f"block {b!r} has no attribute {attr!r} (see "
                                         f"DiscreteBlock)")
            if b.name in names:
                raise ParameterError(f"two blocks are named {b.name!r}")
            names.add(b.name)
            if b.name in self.fmus:
                raise ParameterError(f"block {b.name!r} has the name of an FMU instance")
            if not (isinstance(b.sample_time_s, (int, float)) and b.sample_time_s > 0
                    and math.isfinite(b.sample_time_s)):
                raise ParameterError(f"block {b.name!r}: sample_time_s must be > 0 s, got "
                                     f"{b.sample_time_s!r}")
            for o in b.outputs:
                if not o.startswith(b.name + "."):
                    raise ParameterError(f"block {b.name!r}: output {o!r} must be named "
                                         f"'{b.name}.<signal>'")
                if self.fmu_variable(o) is not None or o in self.slot_of:
                    raise ParameterError(f"block output {o!r} clashes with another signal")
                self.new_slot(o)
        self.block_output_slots = {o for b in system.blocks for o in b.outputs}

    def _add_external_inputs(self) -> dict:
        """The external functions of time: an FMU input they drive, or a new signal. Returns
        {driven input: what drives it}."""
        targets_seen = {}
        for name, fn in self.system.inputs.items():
            if not callable(fn):
                raise ParameterError(f"external input {name!r} must be a function of time")
            target = self.fmu_variable(name)
            if target is None:
                self._check_not_fmu_name(name, "external input")
                if name in self.slot_of:
                    raise ParameterError(f"external input {name!r} clashes with a block output")
                self.external.append((self.slot(name, create_external=True), fn))
            else:
                self._check_input(target, name, "external input")
                slot = self.new_slot(f"__external__:{name}")
                self.external.append((slot, fn))
                self.drive[target] = [(1.0, slot)]
                targets_seen[target] = f"external input {name!r}"
        return targets_seen

    def _add_connections(self, targets_seen: dict) -> None:
        """The connections: each FMU input driven by a linear combination of slots."""
        for pair in self.system.connections:
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2
                    and all(isinstance(s, str) for s in pair)):
                raise ParameterError(f"a connection must be (source, target) strings, got "
                                     f"{pair!r}")
            source, target_name = pair
            target = self.fmu_variable(target_name)
            if target is None:
                raise ParameterError("connection target: " + unknown_name(
                    "FMU input", target_name,
                    [n for f in self.fmus.values() for n in f.inputs]))
            self._check_input(target, target_name, "connection target")
            if target in targets_seen:
                raise ParameterError(f"FMU input {target_name!r} is driven twice (by "
                                     f"{targets_seen[target]} and by {source!r})")
            targets_seen[target] = f"connection from {source!r}"
            terms = []
            for coef, name in parse_linear(source):
                if name is None:
                    terms.append((coef, None))
                    continue
                try:
                    terms.append((coef, self.slot(name)))
                except ParameterError as exc:
                    raise ParameterError(f"connection {source!r} -> {target_name!r}: "
                                         f"{exc}") from None
                self._check_units(name, target, source, target_name)
            self.drive[target] = terms

    def _check_not_fmu_name(self, name: str, what: str) -> None:
        """A new signal may not look like an FMU variable: ``plant.HH`` beside an instance
        ``plant`` (or variables ``plant.*``) is a misspelt FMU variable, and made a free signal
        it would leave the real input at its start value."""
        head = name.partition(".")[0]
        prefixes = set(self.fmus) | {v.partition(".")[0] for f in self.fmus.values()
                                     for v in f.variables if "." in v}
        if "." in name and head in prefixes:
            inputs = [n for f in self.fmus.values() for n in f.inputs]
            raise ParameterError(f"{what}: " + unknown_name("FMU input", name, inputs)
                                 + " (a new signal may not be named like an FMU variable)")

    def _check_external_signals_are_read(self) -> None:
        """An external signal that is no FMU input must feed a connection or a block: one
        that nothing reads is a misspelt name (the input it meant keeps its start value)."""
        read = {n for source, _ in self.system.connections for _, n in parse_linear(source)}
        read |= {n for b in self.system.blocks for n in b.inputs}
        inputs = [n for f in self.fmus.values() for n in f.inputs]
        for name in self.system.inputs:
            if self.fmu_variable(name) is None and name not in read:
                raise ParameterError("external input: " + unknown_name(
                    "FMU input", name, inputs) + "; as a new signal nothing reads it (no "
                    "connection or block takes it)")

    def _check_start_values(self) -> None:
        """Every start value names a settable FMU variable and lies in its declared range;
        states from ``initial_states_from`` are exactly the states of the system's FMUs."""
        if self.system.initial_states_from is not None:
            self._check_initial_states(*self.system.initial_states_from)
        for name, value in self.system.start_values.items():
            var = self.fmu_variable(name)
            if var is None:
                raise ParameterError("start value: " + unknown_name(
                    "FMU variable", name, [n for f in self.fmus.values() for n in f.variables
                                           if n != "time"]))
            self.fmus[var[0]].check_start_value(var[1], value)

    def _check_initial_states(self, source: str, names: tuple[str, ...]) -> None:
        """An FMU of another model as ``initial_states_from`` matches only some states (or
        none): the others would keep their own starts in silence, or its extra names fail as
        unknown start values without saying where they came from."""
        states = [s.name for f in self.fmus.values() for s in f.states]
        ours = set(states)
        given = set(names)
        missing = [n for n in states if n not in given]
        foreign = [n for n in names if n not in ours]
        if missing or foreign:
            def some(items):
                return ", ".join(items[:3]) + (", ..." if len(items) > 3 else "")
            parts = ([f"{len(missing)} of the system's {len(states)} states have no start there "
                      f"({some(missing)})"] if missing else []) + (
                     [f"{len(foreign)} of its {len(names)} states are not the system's "
                      f"({some(foreign)})"] if foreign else [])
            raise ParameterError(f"initial_states_from {source}: {'; '.join(parts)}: an FMU "
                                 f"of another model? expected one whose states are the "
                                 f"system's (the composed FMU of the same components, as "
                                 f"Plant.fmu for experiments/systems/components.yaml)")

    def _check_units(self, name: str, target, source: str, target_name: str) -> None:
        """The signal ``name`` of a connection source carries the unit of the FMU input it
        drives (an empty unit is unknown and not compared)."""
        unit_in = self.fmus[target[0]].unit(target[1])
        unit_out = self.unit(name)
        if unit_in and unit_out and unit_in != unit_out:
            raise ParameterError(f"connection {source!r} -> {target_name!r}: {name!r} is in "
                                 f"{unit_out}, {target_name!r} in {unit_in}; connect a signal "
                                 f"in {unit_in}")

    def _slot_for_var(self, inst: str, var: str) -> int:
        for name in (var, f"{inst}.{var}"):
            if name in self.slot_of and self.fmu_variable(name) == (inst, var):
                return self.slot_of[name]
        owners = [i for i, f in self.fmus.items() if var in f.variables]
        return self.new_slot(var if len(owners) == 1 else f"{inst}.{var}")

    def _check_input(self, target, name, what) -> None:
        inst, var = target
        v = self.fmus[inst].variables[var]
        if v.causality != "input":
            raise ParameterError(f"{what} {name!r} is not an FMU input (causality "
                                 f"{v.causality}); inputs of {inst!r}: "
                                 f"{', '.join(self.fmus[inst].inputs)}")

    # -- dependencies -------------------------------------------------------------------------
    def var_of_slot(self, slot: int):
        name = self.slot_names[slot]
        if name.startswith("__external__:") or name in self.block_output_slots:
            return None
        return self.fmu_variable(name)

    def deps_of(self, slot: int) -> list[int]:
        """Slots that must be computed before ``slot`` within one evaluation."""
        var = self.var_of_slot(slot)
        if var is None:
            return []
        inst, name = var
        if var in self.drive:
            return [s for _, s in self.drive[var] if s is not None]
        f = self.fmus[inst]
        if name in f.state_index:
            return []
        v = f.variables[name]
        if name in f.output_deps and f.output_deps[name] is not None:
            dep_names = [d.name for d in f.output_deps[name]]
        elif v.causality in ("parameter", "independent") or v.variability in ("constant",
                                                                               "fixed", "tunable"):
            dep_names = []
        else:  # unknown dependencies: all inputs of this FMU
            dep_names = f.inputs
        return [self.target_slots[(inst, d)] for d in dep_names if (inst, d) in self.drive]

    def levels(self, slots: set[int]) -> dict[int, int]:
        level: dict[int, int] = {}
        state: dict[int, int] = {}  # 1 visiting, 2 done

        def visit(s, path):
            if state.get(s) == 2:
                return level[s]
            if state.get(s) == 1:
                cycle = path[path.index(s):] + [s]
                raise ParameterError("algebraic loop (direct feedthrough cycle) through the "
                                     "signals " + " -> ".join(self.slot_names[c] for c in cycle))
            state[s] = 1
            deps = self.deps_of(s)
            level[s] = 1 + max((visit(d, path + [s]) for d in deps), default=-1)
            state[s] = 2
            return level[s]

        for s in sorted(slots):
            visit(s, [])
        return level

    def _order_blocks(self) -> None:
        """Dependency order of the blocks (a block reading another's output, directly or
        through FMU feedthrough, steps after it); a cycle is an error."""
        blocks = self.system.blocks
        out_owner = {self.slot_of[o]: b.name for b in blocks for o in b.outputs}

        def ancestors(slot, seen):
            if slot in seen:
                return seen
            seen.add(slot)
            for d in self.deps_of(slot):
                ancestors(d, seen)
            return seen

        deps = {}
        for b in blocks:
            anc = set()
            for name in b.inputs:
                ancestors(self.slot_of[name], anc)
            deps[b.name] = {out_owner[s] for s in anc if s in out_owner} - {b.name}
        order, state = [], {}

        def visit(n, path):
            if state.get(n) == 2:
                return
            if state.get(n) == 1:
                cyc = path[path.index(n):] + [n]
                raise ParameterError("blocks read each other's outputs at the same instant "
                                     "(a loop): " + " -> ".join(cyc))
            state[n] = 1
            for d in sorted(deps[n]):
                visit(d, path + [n])
            state[n] = 2
            order.append(n)

        for b in blocks:
            visit(b.name, [])
        by_name = {b.name: b for b in blocks}
        self.blocks = [by_name[n] for n in order]

    # -- record defaults and units ---------------------------------------------------------------
    def default_record(self) -> list[str]:
        names = []

        def add(n):
            if n not in names and not n.startswith("__external__:"):
                names.append(n)
        for name in self.system.inputs:
            add(name)
        for source, target in self.system.connections:
            for _, n in parse_linear(source):
                if n is not None:
                    add(n)
            add(target)
        for b in self.blocks:
            for n in b.inputs:
                add(n)
            for n in b.outputs:
                add(n)
        return names

    def unit(self, name: str) -> str:
        var = self.fmu_variable(name)
        if var is not None:
            return self.fmus[var[0]].unit(var[1])
        for b in self.system.blocks:
            if name in b.outputs:
                return dict(getattr(b, "units", {}) or {}).get(name, "")
        # an external signal: the unit of an FMU input it feeds directly
        for source, target in self.system.connections:
            terms = parse_linear(source)
            if len(terms) == 1 and terms[0][1] == name:
                tv = self.fmu_variable(target)
                if tv is not None:
                    return self.fmus[tv[0]].unit(tv[1])
        return ""
