"""Co-simulation master: model-exchange FMUs integrated together, plus discrete-time blocks.

A :class:`System` is a set of FMI 3.0 model-exchange FMUs (instance name -> ``.fmu``), the
connections between them (source signal -> FMU input), external time functions driving
signals (a motion plan ramp, a wall-thickness step) and discrete-time blocks (sensors,
controllers, motion plans) with their own sample times. :func:`run` integrates it:

* **Continuous part.** The FMUs' continuous states are concatenated into one vector x and
  integrated by one stiff solver between communication points, with the FMUs' own
  derivatives: every right-hand-side call sets time and states in every FMU, then resolves the
  connections in topological order of the signal graph (an FMU output is read only after every
  input it depends on, by the FMU's ``ModelStructure``, has been set: direct feedthrough; an
  FMU's inputs are set as early and its outputs read as late as that order allows, so that it
  evaluates its model once per call), then reads ``dx/dt`` from every FMU. A cycle in that
  graph is an algebraic loop and an error that names its signals.
* **Jacobian.** Exact, from the FMUs' forward directional derivatives
  (``fmi3GetDirectionalDerivative``): per FMU k the blocks ``A_k = d xdot_k / d x_k``,
  ``B_k = d xdot_k / d u_k``, ``C_k = d y_k / d x_k``, ``D_k = d y_k / d u_k``; with the linear
  connection map ``u = L y + (external)`` the coupled Jacobian is
  ``J = A + B (I - L D)^-1 L C`` (sparse; ``I - L D`` is invertible because there is no
  algebraic loop). FMU columns that share no derivative row (ModelStructure) are seeded
  together; output rows that depend on every state (the tissue's normal force) take one
  adjoint call per row, or without adjoints one forward call per state, the costly part, so
  that a *partial* refresh then keeps C from the last full Jacobian.
  The Newton matrices are factorized by a bordered-banded LU
  (:mod:`.linalg`: banded tissue bed, dense capsule border; :mod:`.jacobian`).
* **Solver.** Radau IIA of order 5 (:mod:`.radau`, :mod:`.integration`), one solver for the
  whole run, tolerances ``0.3 x rtol`` and ``0.3 x rtol x`` each state's nominal (its error
  estimate discounts the stiff contact modes that the forces amplify). It is a one-step
  method, so the restarts at the sample instants and at the breakpoints of the external
  functions (steps, ramp corners, table points; evaluated as left limits at the end of an
  interval) keep the step size, the Jacobian and the LU factors. Modified Newton: J is
  refreshed (partially first) only when Newton fails at a step no longer than one it handled
  or converges slowly. An FMU that refuses a trial state (an input outside its declared range:
  ``fmi3Error``) makes the step shrink; only a persistent failure, a step collapsing to
  rounding level or too many tiny steps is a :class:`CosimError` naming t and the cause.
  Output points are step ends. ``Master(..., method="bdf")`` keeps the first version (scipy's
  BDF restarted cold at every instant) for comparison.
* **Discrete blocks.** At each block's sample instants ``k * sample_time_s`` (time events):
  integrate to the instant, read the signals, step the due blocks in dependency order, apply
  their outputs (zero-order hold until their next instant) and restart the solver.

A connection source is a signal name or a linear combination of signals and constants, e.g.
``"stator.H + stator.D + 0.016 - capsule.delta"`` (the stator-rotor distance h of docs/models.md
2.4, which the composed Plant computes inside). Signals are FMU variables by their structured
name (``plant.F_c``; ``<instance>.<variable>`` when two instances share a name), block outputs
(``controller.D``) and external signals (keys of ``System.inputs`` that are not FMU inputs).

System files (YAML, under ``experiments/``) are described in :mod:`.system_file`; SSP 1.0
``.ssp``/``.ssd`` files are read and written by :mod:`.ssp`.

The modules, each depending only on those above it: :mod:`.errors`, :mod:`.names` (close
matches, linear-combination sources), :mod:`.native` (the compiled kernel), :mod:`.linalg`,
:mod:`.radau`, :mod:`.ssp`, :mod:`.block_types`, :mod:`.system_file`, :mod:`.system`, :mod:`.blocks`, :mod:`.fmu`,
:mod:`.graph`, :mod:`.plan`, :mod:`.evaluation`, :mod:`.compiled_step`, :mod:`.jacobian`,
:mod:`.recording`, :mod:`.events`, :mod:`.integration`, :mod:`.master`.
"""

from lapcam.pipeline.cosim.blocks import ProportionalForceController, SampleHold
from lapcam.pipeline.cosim.errors import CosimError
from lapcam.pipeline.cosim.master import Master, run
from lapcam.pipeline.cosim.system import CosimResult, DiscreteBlock, System, load_system
from lapcam.pipeline.cosim.system_file import TimeFunction, state_starts, time_function

__all__ = ["CosimError", "CosimResult", "DiscreteBlock", "Master", "ProportionalForceController",
           "SampleHold", "System", "TimeFunction", "load_system", "run", "state_starts",
           "time_function"]
