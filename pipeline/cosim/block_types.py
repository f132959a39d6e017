"""The block types a system, scenario or cohort file may name, and how a block is resolved.

A file names a discrete block by its registered type (``class: ForceControlLoop``); the type
is looked up in :data:`BLOCK_TYPES`, the table of the project's own block classes, and only
that table's fixed import paths are ever imported. What a file says is never imported or
called: a file is data that is read, reviewed and shared as data.

A Python block class of the user's own (``class: my_package.blocks:MyBlock``) is imported only
when the user asks for it where it runs: ``--allow-python-blocks`` of ``lapcam cosim`` and
``lapcam closed-loop``, or ``allow_python_blocks=True`` of ``System.from_yaml`` in Python.
Never from an SSP archive's annotation, and never in a cohort sweep (``lapcam sweep`` has no
such option).

This module imports nothing: ``lapcam.pipeline.stage_deps`` reads the table statically to
count the modules a stage's experiment files name.
"""

from __future__ import annotations

#: Registered type -> ``module:Class`` of the project's block class.
BLOCK_TYPES = {
    "SampleHold": "lapcam.pipeline.cosim.blocks:SampleHold",
    "ProportionalForceController": "lapcam.pipeline.cosim.blocks:ProportionalForceController",
    "ForceSensor": "lapcam.pipeline.control.sensors:ForceSensor",
    "HallSensor": "lapcam.pipeline.control.sensors:HallSensor",
    "Arm": "lapcam.pipeline.control.arm:Arm",
    "MotionPlan": "lapcam.pipeline.control.arm:MotionPlan",
    "ForceController": "lapcam.pipeline.control.force_control:ForceController",
    "ForceControlLoop": "lapcam.pipeline.control.force_control:ForceControlLoop",
}

#: The option that lets a file name a Python class of the user's own.
ALLOW_OPTION = "--allow-python-blocks"


def registered_type_of(target: str) -> str | None:
    """The registered type that ``target`` names: the type itself, or the type whose class
    ``target`` spells as an import path (the spelling of earlier files); None otherwise."""
    if target in BLOCK_TYPES:
        return target
    for name, path in BLOCK_TYPES.items():
        if target == path:
            return name
    return None


def types_text() -> str:
    return ", ".join(sorted(BLOCK_TYPES))
