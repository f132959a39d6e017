"""Evaluation of the timed signals: inputs constant between their breakpoints are set once per
integration interval."""

import numpy as np

from lapcam.pipeline.cosim import TimeFunction, run, time_function


def test_a_step_input_set_once_per_interval_equals_one_evaluated_at_every_stage(fmus, scenario):
    """Inputs constant between their breakpoints (YAML steps and constants) are set once per
    integration interval instead of at every solver stage: the same numbers, bit for bit,
    as the same step given as an opaque function of time (evaluated at every stage)."""
    sc = scenario
    paths, _ = fmus
    step = time_function({"step": {"time_s": sc.D_STEP_S, "before": sc.D0_M, "after": sc.D1_M}},
                         "stator.D")
    opaque = TimeFunction(lambda t: step(t), step.breakpoints_s)
    assert step.piecewise_constant and not opaque.piecewise_constant
    results = []
    for fn in (step, opaque):
        system = sc.component_system(paths)
        system.inputs["stator.D"] = fn
        results.append(run(system, 0.3, output_interval_s=0.01, rtol=1e-6,
                           record=["tissue.F_n", "capsule.delta"], progress=False))
    once, every = results
    assert once.stats["steps"] == every.stats["steps"] > 0
    for name in ("tissue.F_n", "capsule.delta"):
        np.testing.assert_array_equal(once[name], every[name])
