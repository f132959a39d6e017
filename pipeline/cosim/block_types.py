"""The block types a system, scenario or cohort file may name, and how a block is resolved.

A file names a discrete block by its registered type (``type: force_control_loop``); the type
is looked up in :data:`BLOCK_TYPES`, the table of the project's own block classes, and only
that table's fixed import paths are ever imported. What a file says is never imported or
called: a file is data that is read, reviewed and shared as data. docs/block_types.md lists
every type with its parameters and units.

Other spellings of a registered type are read as that type, with a one-line notice naming the
``type:`` line to write (:func:`resolve_type`): the class's name (``ForceControlLoop``, under
``type:`` or the ``class:`` key), and any import path inside the ``lapcam`` package that ends
in a registered class's name (``lapcam.pipeline.controller:ForceSensor``: the path a module
of the package once had or will have; nothing of it is imported). A file therefore keeps
working when the package's modules move.

A Python block class of the user's own (``type: my_package.blocks:MyBlock``) is imported only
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
    "sample_hold": "lapcam.pipeline.cosim.blocks:SampleHold",
    "proportional_force_controller": "lapcam.pipeline.cosim.blocks:ProportionalForceController",
    "force_sensor": "lapcam.pipeline.control.sensors:ForceSensor",
    "hall_sensor": "lapcam.pipeline.control.sensors:HallSensor",
    "arm": "lapcam.pipeline.control.arm:Arm",
    "motion_plan": "lapcam.pipeline.control.arm:MotionPlan",
    "force_controller": "lapcam.pipeline.control.force_control:ForceController",
    "force_control_loop": "lapcam.pipeline.control.force_control:ForceControlLoop",
}

#: The version of the system and scenario file format (the ``format:`` key; absent: this one).
FORMAT_VERSION = 1

#: The option that lets a file name a Python class of the user's own.
ALLOW_OPTION = "--allow-python-blocks"

#: The package whose import paths name registered types (never imported from a file).
PACKAGE = "lapcam"


def snake_case(name: str) -> str:
    """``ForceSensor`` -> ``force_sensor``: how a registered type is spelt from its class."""
    return "".join(f"_{c.lower()}" if c.isupper() and i else c.lower()
                   for i, c in enumerate(name))


def class_name(type_name: str) -> str:
    """The Python class name of a registered type (``force_sensor`` -> ``ForceSensor``)."""
    return BLOCK_TYPES[type_name].partition(":")[2]


def resolve_type(target: str) -> tuple[str | None, bool]:
    """(the registered type that ``target`` names, whether ``target`` is another spelling of
    it than the type itself); (None, False) when it names none (an unknown type, or a Python
    class of the user's own)."""
    if target in BLOCK_TYPES:
        return target, False
    module, sep, cls = target.rpartition(":")
    if sep and not (module == PACKAGE or module.startswith(PACKAGE + ".")):
        return None, False
    for name in BLOCK_TYPES:
        if cls == class_name(name):
            return name, True
    return None, False


def types_text() -> str:
    return ", ".join(sorted(BLOCK_TYPES))
