"""The lab: one servo trial owned by one background thread, driven by commands, read as snapshots.

:mod:`~webapp.lab.commands` says what the GUI may ask, :mod:`~webapp.lab.state` runs the servo
thread (:class:`~webapp.lab.state.LabState`), :mod:`~webapp.lab.model` is what that thread owns
and :mod:`~webapp.lab.handlers` how it applies each command; :mod:`~webapp.lab.snapshot` is what
it publishes. No viser here, and nothing scientific either: the servo, the stage, the
microscope and the scenarios are the core's.
"""
