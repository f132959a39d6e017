"""CasADi model builders, one module per physical component (docs/models.md 2).

Each builder is a pure function from a frozen parameter object to a
:class:`lapcam.models.base.ComponentModel`; the same object feeds the native CasADi
integrator and the FMU export, so a model exists once.
"""
